"""``kneenav study``: results as they finish, resume, tables and figures on disk."""

from __future__ import annotations

import json

import pandas as pd

from kneenav.cli import main


def _lines(path):
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def test_sensitivity_study_command_writes_and_resumes(tmp_path, capsys):
    out = tmp_path / "sens"
    args = ["study", "sensitivity", "--synthetic", "2", "--trials", "3", "--points", "300",
            "--workers", "1", "--no-progress", "--out", str(out)]
    assert main(args) == 0
    records = _lines(out / "results.jsonl")
    assert len(records) == 6 and {r["trial"] for r in records} == {0, 1, 2}
    files = {p.name for p in out.rglob("*") if p.is_file()}
    assert any(f.endswith(".csv") for f in files)
    # a re-run finds every trial done: nothing is registered again, the results are the same
    assert main(args) == 0
    assert _lines(out / "results.jsonl") == records
    capsys.readouterr()


def test_cohort_and_patient_atlas_commands(tmp_path, capsys):
    out = tmp_path / "cohort"
    assert main(["study", "cohort", "--synthetic", "3", "--points", "300", "--workers", "1",
                 "--no-progress", "--out", str(out)]) == 0
    manifest = next(out.rglob("manifest.csv"))
    ids = pd.read_csv(manifest)["id"].tolist()
    pa = tmp_path / "pa"
    assert main(["study", "patient-atlas", "--manifest", str(manifest), "--patient", ids[-1],
                 "--points", "300", "--workers", "1", "--no-progress", "--out", str(pa)]) == 0
    text = capsys.readouterr().out
    assert "t" in text and "F" in text
    assert any(p.suffix == ".png" for p in out.rglob("*"))


def test_study_errors(tmp_path, capsys):
    assert main(["study", "cohort", "--manifest", str(tmp_path / "none.csv"),
                 "--out", str(tmp_path / "o")]) == 2
    assert "error:" in capsys.readouterr().err
