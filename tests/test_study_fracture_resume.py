"""The fracture study script resumes only its own records: a folder of another seed,
another number of synthetic femurs or other code is refused with one error line, and
nothing is run (regression: its keys do not hold the seed, and it resumed any record
whose key matched, so a folder of seed 0 resumed with --seed 1 mixed the two)."""

import json

import pytest
from conftest import study_module


def _study():
    return study_module("fracture_malalignment.py", "fracture_malalignment_resume")


def _folder(tmp_path, study, **fp):
    out = tmp_path / "out"
    out.mkdir()
    job = study.jobs(7, 0, True)[0]
    from kneenav.evaluation.provenance import provenance

    rec = {"key": job.key, "fingerprint": study.study_fingerprint(**fp), "ok": False,
           "reason": "a stored record", **provenance()}  # stamped as run_jobs does
    (out / "results.jsonl").write_text(json.dumps(rec) + "\n")
    return out


@pytest.mark.parametrize("fp", [dict(n_synthetic=7, seed=1), dict(n_synthetic=5, seed=0)])
def test_a_folder_of_another_seed_or_cohort_is_refused(tmp_path, capsys, monkeypatch, fp):
    study = _study()
    monkeypatch.setattr(study, "run_jobs", lambda *a, **k: pytest.fail("a job was run"))
    out = _folder(tmp_path, study, **fp)
    assert study.main(["--out", str(out), "--quick", "--seed", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ")
    assert "another configuration" in err[0] and "new --out" in err[0]


def test_a_folder_of_other_code_is_refused_saying_so(tmp_path, capsys, monkeypatch):
    study = _study()
    out = _folder(tmp_path, study, n_synthetic=7, seed=0)
    monkeypatch.setattr(study, "run_jobs", lambda *a, **k: pytest.fail("a job was run"))
    from kneenav.evaluation import provenance

    monkeypatch.setattr(provenance, "code_fingerprint", lambda: "0123456789abcdef")
    study._CACHE.clear()  # the fingerprint is kept per process
    assert study.main(["--out", str(out), "--quick"]) == 2
    assert "other kneenav code" in capsys.readouterr().err


def test_other_femur_files_or_script_code_are_another_configuration(tmp_path, monkeypatch):
    study = _study()
    before = study.study_fingerprint(7, 0)
    study._CACHE.clear()
    import kneenav.cohort.synthetic as synthetic

    (tmp_path / "other_femur.ply").write_bytes(b"ply\n")  # other femur files
    monkeypatch.setattr(synthetic, "FEMURS", tmp_path)
    assert study.study_fingerprint(7, 0) != before
    monkeypatch.undo()
    study._CACHE.clear()
    assert study.study_fingerprint(7, 0) == before
    from kneenav.evaluation import provenance

    monkeypatch.setattr(provenance, "code_text", lambda source: source + "\nX = 1")
    study._CACHE.clear()
    assert study.study_fingerprint(7, 0) != before


def test_a_record_of_the_same_run_is_resumed_not_rerun(tmp_path):
    study = _study()
    out = _folder(tmp_path, study, n_synthetic=7, seed=0)
    store = study.ResultStore(out / "results.jsonl")
    jobs = study.jobs(7, 0, True)
    assert study.check_resumable(store, jobs[0].key, jobs[0].fingerprint)
    assert not study.check_resumable(store, jobs[1].key, jobs[1].fingerprint)
