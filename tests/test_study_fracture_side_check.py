"""The side-check study's report from saved records: counts per side, the ratios it decides
on, the wrong-side answers that would look right, and a wrong file as one error line."""

import json

from conftest import study_module


def _module():
    return study_module("fracture_side_check.py", "fracture_side_check")


def _run(accepted, given, mirrored, reasons=(), end="condyles", err=1.0):
    sc = None if given is None else {"end": end, "given_rms_mm": given,
                                     "mirrored_rms_mm": mirrored,
                                     "other_side": mirrored < 0.8 * given}
    return {"accepted": accepted, "reasons": list(reasons), "side_check": sc,
            "error": {"x_mm": err}, "time_s": 1.0}


def test_the_report_counts_what_the_check_catches_and_what_it_costs():
    mod = _module()
    recs = [{"patient": "P", "config": 0, "side": "right",
             "given": _run(True, 1.0, 1.5),
             "other": _run(False, 1.5, 0.5, ["the condyles in view fit ... check --side"])},
            {"patient": "Q", "config": 1, "side": "left",
             "given": _run(True, None, None),
             "other": _run(True, None, None, err=42.0)},
            {"patient": "R", "config": 2, "side": "left",
             "given": {"failed": "no fit"}, "other": _run(False, 2.0, 1.9, ["rms", "turn"])}]
    s = mod.report(recs)
    g, o = s["given"], s["other"]
    assert (g["runs"], g["failed"], g["accepted"], g["flagged"], g["no_end_in_view"]) == \
        (3, 1, 2, 0, 1)
    assert g["ratios"] == {"condyles": (1.5, 1.5, 1)}
    assert (o["accepted"], o["flagged"], o["flagged_alone"], o["no_end_in_view"]) == (1, 1, 1, 1)
    assert o["ratios"]["condyles"][0] == 0.5 / 1.5 and o["ratios"]["condyles"][2] == 2
    # the wrong side accepted where nothing could tell it: printed with its errors
    assert o["accepted_errors"] == [{"patient": "Q", "config": 1, "x_mm": 42.0}]


def test_a_file_it_did_not_write_is_one_error_line(tmp_path, capsys):
    mod = _module()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"not": "records"}))
    assert mod.main(["--report", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "--json" in err[0]
    good = tmp_path / "good.json"
    good.write_text(json.dumps([{"patient": "P", "config": 0, "side": "right",
                                 "given": _run(True, 1.0, 1.5),
                                 "other": _run(False, 1.5, 0.5, ["x"])}]))
    png = tmp_path / "side.png"
    assert mod.main(["--report", str(good), "--plot", str(png)]) == 0
    assert "1 saved file(s): 1 cases" in capsys.readouterr().out
    assert png.stat().st_size > 5_000
