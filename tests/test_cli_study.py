"""``kneenav study``: results as they finish, resume, tables and figures on disk."""

from __future__ import annotations

import json

import pandas as pd
import pytest
from conftest import FEMURS

import kneenav
from kneenav.cli import main

#: --synthetic without --femurs derives the cohort from the shared femurs beside the checkout
needs_shared = pytest.mark.skipif(not FEMURS.is_dir(),
                                  reason=f"shared femur meshes not available in {FEMURS}")


def _lines(path):
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


@needs_shared
def test_sensitivity_study_command_writes_and_resumes(tmp_path, capsys):
    out = tmp_path / "sens"
    args = ["study", "sensitivity", "--synthetic", "3", "--trials", "3", "--points", "300",
            "--workers", "1", "--no-progress", "--out", str(out)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "deformed from LHDL_CT_femur_r, MC22_femur_l, MC22_femur_r" in text
    assert "excluded 1 patient(s) (P01): deformations of the atlas's own bone" in text
    records = _lines(out / "results.jsonl")
    assert len(records) == 6 and {r["trial"] for r in records} == {0, 1, 2}
    assert {r["patient"] for r in records} == {"P02", "P03"}
    assert {r["kneenav_version"] for r in records} == {kneenav.__version__}
    files = {p.name for p in out.rglob("*") if p.is_file()}
    assert any(f.endswith(".csv") for f in files)
    # a re-run finds every trial done: nothing is registered again, the results are the same
    assert main(args) == 0
    assert _lines(out / "results.jsonl") == records
    capsys.readouterr()


@needs_shared
def test_cohort_and_patient_atlas_commands(tmp_path, capsys):
    out = tmp_path / "cohort"
    # 5 femurs: P01 and P04 are the LHDL atlas's own bone, P02 (scale 1.27) is rejected
    assert main(["study", "cohort", "--synthetic", "5", "--points", "300", "--workers", "1",
                 "--no-progress", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "(2 accepted patients; 1 rejected by the verdict, left out of this table: P02: " \
        "implausible scales" in text
    manifest = next(out.rglob("manifest.csv"))
    ids = pd.read_csv(manifest)["id"].tolist()
    pa = tmp_path / "pa"
    assert main(["study", "patient-atlas", "--manifest", str(manifest), "--patient", ids[0],
                 "--points", "300", "--workers", "1", "--no-progress", "--out", str(pa)]) == 0
    text = capsys.readouterr().out
    assert "t" in text and "F" in text
    assert any(p.suffix == ".png" for p in out.rglob("*"))


def test_study_errors(tmp_path, capsys):
    assert main(["study", "cohort", "--manifest", str(tmp_path / "none.csv"),
                 "--out", str(tmp_path / "o")]) == 2
    assert "error:" in capsys.readouterr().err
    # options are checked before any cohort is built (regressions from review 3)
    afile = tmp_path / "taken.csv"
    afile.write_text("x")
    for extra, said in ((["cohort", "--out", str(afile)], "--out"),
                        (["sensitivity", "--trials", "0"], "--trials"),
                        (["sensitivity", "--rotation-deg", "nan"], "--rotation-deg"),
                        (["cohort", "--points", "0"], "--points"),
                        (["cohort", "--workers", "0"], "--workers"),
                        (["patient-atlas", "--patient", "P01", "--synthetic", "2"], "--synthetic"),
                        (["cohort", "--tolerance", "2"], "--tolerance")):
        args = ["study", *extra]
        if "--out" not in extra:
            args += ["--out", str(tmp_path / "o2")]
        if "--synthetic" not in extra:
            args += ["--synthetic", "3"]
        assert main(args) == 2, extra
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error:") and said in err[0], err
    assert not (tmp_path / "o2").exists()


@needs_shared
def test_rerun_with_other_settings_is_refused(tmp_path, capsys):
    out = tmp_path / "c"
    base = ["study", "cohort", "--points", "200", "--workers", "1", "--no-progress",
            "--out", str(out)]
    assert main(base + ["--synthetic", "2"]) == 0
    text = capsys.readouterr().out
    # the summary: one block per atlas, measurements as rows, statistics as columns
    lines = text.splitlines()
    i = next(i for i, ln in enumerate(lines) if ln.startswith("atlas "))
    assert lines[i + 1].split() == ["mean", "SD", "min", "max", "n"]
    assert lines[i + 2].split()[0] == "knee_ml_mm" and len(lines[i + 2].split()) == 6
    # another cohort size or seed in the same folder: refused, nothing overwritten
    for extra in (["--synthetic", "3"], ["--synthetic", "2", "--seed", "1"]):
        assert main(base + extra) == 2
        assert "another configuration" in capsys.readouterr().err
    # same cohort (via its manifest), other study settings: refused as well
    manifest = str(out / "cohort" / "manifest.csv")
    for extra in (["--tolerance", "1e-4"], ["--seed", "1"], ["--all-vertices"]):
        assert main(base + ["--manifest", manifest] + extra) == 2
        assert "another configuration" in capsys.readouterr().err
    before = _lines(out / "results.jsonl")
    assert main(base + ["--manifest", manifest]) == 0  # the same settings resume
    assert _lines(out / "results.jsonl") == before


@needs_shared
def test_sensitivity_prints_both_table1_columns(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["study", "sensitivity", "--synthetic", "2", "--trials", "2", "--points",
                 "200", "--workers", "1", "--no-progress", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "all trials" in text and "excluding trials in a worse local minimum" in text
    assert "trials ended in a worse ICP local minimum; flagged when final RMS" in text
    t = pd.read_csv(out / "sensitivity_table1.csv", index_col=0)
    assert t.loc["trials in a worse local minimum"].iloc[0] == 0


@pytest.mark.parametrize("address, said", [
    ("localhost", "not of the form tcp://HOST:PORT"),
    ("tcp://localhost", "not of the form tcp://HOST:PORT"),
    ("tcp://127.0.0.1:99999", "not of the form tcp://HOST:PORT"),
    ("tcp://127.0.0.1:1", "no dask scheduler answered at tcp://127.0.0.1:1 within 5 s"),
])
def test_bad_or_unreachable_scheduler_is_one_error_line(tmp_path, capsys, address, said):
    # checked before any work: the (missing) manifest is never read
    code = main(["study", "cohort", "--manifest", str(tmp_path / "none.csv"), "--scheduler",
                 address, "--no-progress", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error:") and len(err.strip().splitlines()) == 1
    assert said in err


def test_synthetic_femurs_from_the_environment_or_a_clear_error(tmp_path, capsys, monkeypatch):
    from test_cohort_bases import quick_bases

    import kneenav.cohort.bases as bases

    monkeypatch.setattr(bases, "CHECKOUT_FEMURS", tmp_path / "no-checkout")
    monkeypatch.delenv(bases.FEMURS_ENV, raising=False)
    args = ["study", "cohort", "--synthetic", "2", "--points", "150", "--workers", "1",
            "--no-progress"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    for said in ("--femurs DIR", "KNEENAV_FEMURS=DIR", str(tmp_path / "no-checkout")):
        assert said in err
    monkeypatch.setenv(bases.FEMURS_ENV, str(quick_bases(tmp_path / "femurs")))
    assert main(args + ["--out", str(tmp_path / "b")]) == 0
    text = capsys.readouterr().out
    assert "synthetic cohort: 2 femurs" in text and "deformed from atlasbone, other" in text
    assert "excluded 1 patient(s) (P01)" in text
    assert {r["patient"] for r in _lines(tmp_path / "b" / "results.jsonl")} == {"P02"}
