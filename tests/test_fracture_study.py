"""``kneenav study fracture``: a one-femur, one-configuration study, resumed, and its errors."""

import json

from conftest import femur_path

from kneenav.cli import main
from kneenav.fracture.study import DOFS


def test_study_fracture_runs_and_resumes(tmp_path, capsys):
    manifest = tmp_path / "m.csv"
    manifest.write_text(f"id,mesh\nMC22_r,{femur_path('MC22_femur_r.ply')}\n")
    out = tmp_path / "out"
    args = ["study", "fracture", "--manifest", str(manifest), "--configurations", "1",
            "--workers", "1", "--no-progress", "--out", str(out)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "1 of 1 cases measured" in text and "varus_valgus_deg" in text
    lines = (out / "results.jsonl").read_text().splitlines()
    rec = json.loads(lines[0])
    assert len(lines) == 1 and rec["ok"] and rec["atlas"] == "LHDL_CT_femur_r"
    assert set(DOFS) <= set(rec["error"]) and set(DOFS) <= set(rec["truth"])
    # the error is the estimate minus the simulator's truth
    for k in DOFS:
        assert abs(rec["estimate"][k] - rec["truth"][k] - rec["error"][k]) < 1e-9
    # the verdict travels with the record, and the summary counts its rejections
    assert rec["accepted"] == (not rec["unreliable"]) and "femoral_head_in_view" in rec
    assert f"rejected by the verdict: {int(not rec['accepted'])}" in text
    assert main(args) == 0  # resumed: nothing re-run
    assert len((out / "results.jsonl").read_text().splitlines()) == 1
    assert "1 of 1 cases measured" in capsys.readouterr().out


def test_study_fracture_user_errors(tmp_path, capsys):
    manifest = tmp_path / "m.csv"
    manifest.write_text(f"id,mesh\nMC22_r,{femur_path('MC22_femur_r.ply')}\n")
    base = ["study", "fracture", "--manifest", str(manifest), "--out", str(tmp_path / "o")]
    assert main(base + ["--configurations", "4"]) == 2
    assert "configurations" in capsys.readouterr().err
    lhdl = tmp_path / "a.csv"  # the atlas's own bone is the only femur
    lhdl.write_text(f"id,mesh\nLHDL,{femur_path('LHDL_CT_femur_r.ply')}\n")
    assert main(["study", "fracture", "--manifest", str(lhdl), "--out",
                 str(tmp_path / "p")]) == 2
    assert "own bone" in capsys.readouterr().err
