"""What a version-aware atlas choice could gain: each rule keeps the atlas it says, on
constructed study records with known rotation errors, RMS and version differences."""


import pytest
from conftest import study_module

from kneenav.evaluation.store import ResultStore


def _module():
    return study_module("fracture_version_choice.py", "fracture_version_choice")


def _rec(patient, arm, rotation, rms, version_diff, *, config=0, head=True, accepted=True,
         rep=0, base=None):
    return {"key": f"{patient}/c{config}/{arm}/r{rep}", "ok": True, "patient": patient,
            "base": base or patient, "config": config, "arm": arm, "atlas": arm, "rep": rep,
            "femoral_head_in_view": head, "accepted": accepted,
            "error": {"rotation_deg": rotation}, "proximal_rms_mm": rms,
            "patient_version_deg": 10.0, "atlas_version_deg": 10.0 + version_diff,
            "axial_correction_mm": 0.0}


def _records():
    return [
        # the lower RMS is the atlas with the larger version difference and rotation error
        _rec("P1", "LHDL", -8.0, 0.5, 20.0), _rec("P1", "MC22_r", 2.0, 1.5, -4.0),
        # here the lower RMS is also the better one; MC22_r not accepted
        _rec("P2", "LHDL", 1.0, 0.4, 3.0, base="LHDL_CT_femur_r"),
        _rec("P2", "MC22_r", 6.0, 1.9, 12.0, accepted=False),
        # MC22_r has the lower RMS; the smaller version difference (LHDL) is not the smaller
        # error; a rotation stored unwrapped (350 deg = -10)
        _rec("P5", "LHDL", 350.0, 1.2, 2.0, base="MC22_femur_r"),
        _rec("P5", "MC22_r", 4.0, 0.8, 9.0, base="MC22_femur_r"),
        # a tie in RMS and version keeps the first atlas (LHDL)
        _rec("P6", "LHDL", 3.0, 1.0, 5.0), _rec("P6", "MC22_r", 7.0, 1.0, -5.0),
        # not counted: no head in view, one atlas only, a repetition
        _rec("P3", "LHDL", 30.0, 0.1, 1.0, head=False), _rec("P3", "MC22_r", 1.0, 2.0, 1.0),
        _rec("P4", "LHDL", 50.0, 0.1, 1.0),
        _rec("P1", "LHDL", 99.0, 0.1, 0.0, rep=1), _rec("P1", "MC22_r", 99.0, 0.2, 0.0, rep=1),
    ]


def test_each_rule_keeps_its_atlas():
    mod = _module()
    ps = mod.pairs(_records())
    assert [p["case"][1] for p in ps] == ["P1", "P2", "P5", "P6"]
    # P2 derives from LHDL's bone, P5 from MC22_r's
    assert [p["independent"] for p in ps] == [True, False, False, True]
    rule = {r: [mod.choose(p, r) for p in ps] for r in mod.CHOICES}
    assert rule["LHDL"] == [8.0, 1.0, pytest.approx(10.0), 3.0]
    assert rule["MC22_r"] == [2.0, 6.0, 4.0, 7.0]
    assert rule["rms"] == [8.0, 1.0, 4.0, 3.0]
    assert rule["version"] == [2.0, 1.0, pytest.approx(10.0), 3.0]
    assert rule["best"] == [2.0, 1.0, 4.0, 3.0]
    s = mod.summarise(ps)
    assert s["all"]["n"] == 4
    assert s["all"]["rms"] == pytest.approx((4.0, 8.0))
    assert s["all"]["version"] == pytest.approx((4.0, 10.0))
    assert s["all"]["best"] == pytest.approx((2.5, 4.0))
    assert s["both accepted"]["n"] == 3 and s["both accepted"]["rms"] == pytest.approx((5.0, 8.0))
    assert s["independent"]["n"] == 2
    assert s["independent"]["version"] == pytest.approx((2.5, 3.0))


def test_the_command_prints_the_table_and_says_what_is_missing(tmp_path, capsys):
    mod = _module()
    d = tmp_path / "study"
    d.mkdir()
    ResultStore(d / "results.jsonl").extend(_records())
    assert mod.main([str(d)]) == 0
    out = capsys.readouterr().out
    assert "all (4)" in out and "independent (2)" in out
    # the same folder given twice counts once
    assert mod.main([str(d), str(d)]) == 0
    assert "all (4)" in capsys.readouterr().out
    assert mod.main([str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and err.count("\n") == 1 and "--out" in err
    e = tmp_path / "empty"
    e.mkdir()
    ResultStore(e / "results.jsonl").extend([_rec("P4", "LHDL", 5.0, 0.1, 1.0)])
    assert mod.main([str(e)]) == 2
    assert "nothing to compare" in capsys.readouterr().err


def test_records_with_the_proxy_version_or_missing_fields_are_refused(tmp_path, capsys):
    """Study records from before the neck-axis version carry a landmark proxy under the same
    keys: they are refused, as is a record missing a field, each with one error line."""
    mod = _module()
    old = [{k: v for k, v in r.items() if k != "axial_correction_mm"} for r in _records()]
    with pytest.raises(mod.KneenavError, match="predates the neck-axis"):
        mod.pairs(old)
    for name, recs in (("old", old), ("broken", [{**_records()[0], "error": {}},
                                                 *_records()[1:]])):
        d = tmp_path / name
        d.mkdir()
        ResultStore(d / "results.jsonl").extend(recs)
        assert mod.main([str(d)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error:") and err.count("\n") == 1
