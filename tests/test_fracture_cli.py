"""``kneenav fracture simulate|malalignment`` end to end, and its user errors."""

import json

from conftest import femur_path

from kneenav.atlas import data_path
from kneenav.cli import main
from kneenav.fracture.decompose import DOF


def test_simulate_then_measure(tmp_path, capsys):
    femur = femur_path("MC22_femur_r.ply")
    case = tmp_path / "case"
    assert main(["fracture", "simulate", str(femur), "--gap", "20", "--seed", "3",
                 "--pieces", "2", "--out", str(case)]) == 0
    truth = json.loads((case / "truth.json").read_text())
    assert set(DOF) <= set(truth) and truth["gap_mm"] == 20.0
    out = tmp_path / "m"
    rc = main(["fracture", "malalignment", "--proximal", str(case / "proximal.ply"),
               "--distal", str(case / "distal.ply"), "--comminution",
               *[str(p) for p in sorted(case.glob("comminution_*.ply"))],
               "--side", "right", "--atlas", str(data_path("LHDL_CT_femur_r.ply")),
               "--atlas", str(femur), "--truth", str(case / "truth.json"), "--out", str(out)])
    text = capsys.readouterr().out
    assert "varus/valgus" in text and "error" in text
    est = json.loads((out / "malalignment.json").read_text())
    # both atlases are accepted, but LHDL's varus/valgus is 5.4 deg off the truth and 5.3
    # from the patient's own femur's: where accepted atlases disagree beyond a tolerance,
    # nothing says which is right, so nothing is measured and the run exits 1
    assert rc == 1 and est["unreliable"] == [*DOF, "leg_length_mm"]
    assert "disagree on varus/valgus" in text and "verdict: REJECTED" in text
    assert "accepted on its own" in text and not est["accepted"]
    assert all(v is None for v in est["within_tolerance"].values())
    # of two atlases the one with the better proximal fit is kept: the patient's own femur
    choice = est["atlas_choice"]
    assert [c["error"] for c in choice] == [None, None]
    assert choice[1]["proximal_rms_mm"] < choice[0]["proximal_rms_mm"]
    assert est["atlas"] == choice[1]["atlas"] and "<- kept" in text
    for k in DOF:  # the patient's own femur as the atlas: the oracle
        assert abs(est[k] - truth[k]) <= 0.5
    assert (out / "malalignment.png").stat().st_size > 10_000
    # the femoral head in view is checked against the side given
    assert "side: the femoral head fit the atlas at" in text
    assert "nothing says it is not right" in text
    assert est["side_check"]["end"] == "femoral head" and not est["side_check"]["other_side"]


def test_user_errors(tmp_path, capsys):
    assert main(["fracture", "malalignment", "--proximal", str(tmp_path / "none.ply"),
                 "--distal", str(tmp_path / "none.ply"), "--side", "left"]) == 2
    assert capsys.readouterr().err.startswith("error:")
    assert main(["fracture", "simulate", str(femur_path("MC22_femur_r.ply")), "--gap", "2",
                 "--out", str(tmp_path / "x")]) == 2
    assert "gap_mm" in capsys.readouterr().err
    assert main(["fracture"]) == 2


def test_a_truth_file_without_every_dof_is_refused_before_the_measurement(tmp_path, capsys):
    # regression (review 2026-12-23): a truth.json missing rotation_deg raised a raw
    # KeyError after the whole measurement, exit 1 (the code of a rejected result)
    pieces = ["--proximal", str(tmp_path / "p.ply"), "--distal", str(tmp_path / "d.ply"),
              "--side", "right"]
    bad = tmp_path / "truth.json"
    bad.write_text(json.dumps({k: 1.0 for k in DOF if k != "rotation_deg"}))
    assert main(["fracture", "malalignment", *pieces, "--truth", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "rotation_deg" in err and "leg_length_mm" in err
    bad.write_text(json.dumps([1, 2, 3]))
    assert main(["fracture", "malalignment", *pieces, "--truth", str(bad)]) == 2
    assert "JSON object" in capsys.readouterr().err
    bad.write_text(json.dumps({**{k: 1.0 for k in DOF}, "leg_length_mm": "30"}))
    assert main(["fracture", "malalignment", *pieces, "--truth", str(bad)]) == 2
    assert "leg_length_mm" in capsys.readouterr().err
