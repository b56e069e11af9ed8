"""Synthetic cohort, manifest, cohort and patient-as-atlas studies (small and fast)."""

from __future__ import annotations

import json
import re
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from kneenav.anatomy.landmarks import POINT_FIELDS
from kneenav.atlas import Atlas, load_default_atlas
from kneenav.cohort import (
    cohort_study,
    deform_points,
    draw_parameters,
    patient_as_atlas_study,
    read_manifest,
    synthetic_cohort,
    write_cohort,
)
from kneenav.errors import KneenavError
from kneenav.evaluation import TRE_FIELDS, ResultStore


@pytest.fixture(scope="module")
def cohort(femur_dir):
    if not femur_dir.is_dir():
        pytest.skip(f"shared femurs not available in {femur_dir}")
    return synthetic_cohort(4, 5, directory=femur_dir)


@pytest.fixture(scope="module")
def manifest(cohort, tmp_path_factory):
    return write_cohort(cohort, tmp_path_factory.mktemp("cohort"))


def test_cohort_is_reproducible_and_mixed(cohort, femur_dir):
    again = synthetic_cohort(4, 5, directory=femur_dir)
    assert [f.id for f in cohort] == ["P01", "P02", "P03", "P04"]
    assert all(np.array_equal(a.surface.vertices, b.surface.vertices)
               for a, b in zip(cohort, again, strict=True))
    assert {f.landmarks.side for f in cohort} == {"left", "right"}
    assert cohort[3].mirrored and not cohort[0].mirrored


def test_landmarks_follow_the_deformation(cohort, femur_dir):
    from kneenav.cohort import base_femurs

    name, surf, lm = base_femurs(femur_dir)[0]
    p = draw_parameters(np.random.default_rng(0))
    moved = deform_points(surf.vertices, p, lm)
    # identity parameters: nothing moves
    zero = dict.fromkeys(p, 0.0)
    assert np.allclose(deform_points(surf.vertices, zero, lm), surf.vertices, atol=1e-9)
    # a landmark that is a vertex moves exactly like that vertex
    f = cohort[0]
    i = int(np.argmin(np.linalg.norm(surf.vertices - lm.knee_center, axis=1)))
    assert np.allclose(deform_points(surf.vertices[i:i + 1], p, lm), moved[i:i + 1])
    # deformed hip and knee stay on the mechanical axis and the knee on the surface
    L = f.landmarks
    for name_ in POINT_FIELDS:
        assert np.isfinite(getattr(L, name_)).all()
    assert f.surface.closest(L.knee_center[None]).distances[0] < 1.0


def test_manifest_roundtrip_and_errors(manifest, tmp_path):
    entries = read_manifest(manifest)
    assert [e.id for e in entries] == ["P01", "P02", "P03", "P04"]
    assert all(e.mesh.exists() and e.landmarks.exists() for e in entries)
    bad = tmp_path / "bad.csv"
    pd.DataFrame({"id": ["a"], "mesh": ["nope.ply"]}).to_csv(bad, index=False)
    with pytest.raises(KneenavError, match="does not exist"):
        read_manifest(bad)
    pd.DataFrame({"name": ["a"]}).to_csv(bad, index=False)
    with pytest.raises(KneenavError, match="column 'id'"):
        read_manifest(bad)


def test_cohort_and_patient_atlas(manifest, tmp_path):
    entries = read_manifest(manifest)
    atlas = load_default_atlas()
    if atlas.landmarks is None:
        pytest.skip("default atlas landmarks not shipped")
    kw = dict(n_points=300, seed=2, workers=1, progress=False)
    c = cohort_study(entries, atlas, store=tmp_path / "r.jsonl", **kw)
    # P01 and P04 are deformations of the default atlas's own bone (LHDL): left out
    assert c.excluded == {atlas.name: ["P01", "P04"]}
    assert "excluded 2 patient(s) (P01, P04): deformations of the atlas's own bone" in (
        c.format_summary())
    assert list(c.results["patient"]) == ["P02", "P03"]
    assert set(TRE_FIELDS) <= set(c.results.columns)
    assert (c.results["rms_mm"] < 3.0).all()
    paths = c.save(tmp_path)
    assert pd.read_parquet(paths["parquet"]).shape == c.results.shape
    again = cohort_study(entries, atlas, store=tmp_path / "r.jsonl", **kw)  # all resumed
    pd.testing.assert_frame_equal(again.results, c.results)
    r = patient_as_atlas_study(entries, "P01", atlas, store=tmp_path / "r.jsonl", **kw)
    assert set(r.results["atlas"]) == {atlas.name, "patient-P01"}
    assert "P01" not in set(r.results["patient"])
    # P04 shares P01's base bone and the default atlas's: excluded against both atlases
    assert r.excluded == {atlas.name: ["P04"], "patient-P01": ["P04"]}
    assert set(r.results["patient"]) == {"P02", "P03"}
    assert "excluded 1 patient(s) (P04)" in r.format_table()
    assert list(r.comparison.index) == list(TRE_FIELDS)
    assert {"t", "p_t", "F", "p_F"} <= set(r.comparison.columns)
    assert "t-test alpha 0.01" in r.format_table()
    from kneenav.evaluation.plots import tre_figure

    tre_figure(r.results, tmp_path / "fig.png")
    assert (tmp_path / "fig.png").stat().st_size > 1000
    with pytest.raises(KneenavError, match="not in the manifest"):
        patient_as_atlas_study(entries, "P99", atlas, **kw)


def test_base_femurs_folder_is_explicit(tmp_path):
    from kneenav.cohort import base_femurs

    with pytest.raises(KneenavError, match="does not exist.*directory="):
        base_femurs(tmp_path / "nowhere")
    with pytest.raises(KneenavError, match="no base femurs found"):
        base_femurs(tmp_path)


def _entries_atlas(manifest):
    atlas = load_default_atlas()
    if atlas.landmarks is None:
        pytest.skip("default atlas landmarks not shipped")
    return read_manifest(manifest), atlas


def test_cohort_resume_refuses_another_configuration(manifest, tmp_path, monkeypatch):
    entries, atlas = _entries_atlas(manifest)
    entries = entries[1:3]  # P02, P03 (P01 is the default atlas's own bone)
    kw = dict(n_points=200, seed=2, workers=1, progress=False)
    store = tmp_path / "r.jsonl"
    first = cohort_study(entries, atlas, store=store, **kw)
    assert all(len(r["fingerprint"]) == 16 for r in ResultStore(store).records())
    for change in (dict(seed=3), dict(n_points=250), dict(all_vertices=True),
                   dict(noise_mm=0.5), dict(tolerance=1e-4), dict(model="rigid")):
        with pytest.raises(KneenavError, match="another configuration.*new --out"):
            cohort_study(entries, atlas, store=store, **{**kw, **change})
    # an atlas of the same name but another mesh
    moved = Atlas(atlas.surface.transformed(np.diag([1.01, 1.0, 1.0, 1.0])),
                  atlas.landmarks, atlas.name)
    with pytest.raises(KneenavError, match="another configuration"):
        cohort_study(entries, moved, store=store, **kw)
    # a patient whose mesh changed on disk (same id, same landmark file)
    with pytest.raises(KneenavError, match="another configuration"):
        cohort_study([entries[0], replace(entries[1], mesh=entries[0].mesh)], atlas,
                     store=store, **kw)
    # results of another kneenav version or other registration defaults: refused, saying so
    import importlib

    import kneenav

    icp_module = importlib.import_module("kneenav.registration.icp")  # not the icp function

    was = re.escape(kneenav.__version__)
    with monkeypatch.context() as m:
        m.setattr(kneenav, "__version__", "99.0")
        with pytest.raises(KneenavError, match=rf"written by kneenav {was}, this is kneenav "
                                               r"99\.0.*nothing was re-run"):
            cohort_study(entries, atlas, store=store, **kw)
    import kneenav.method as method

    for where, name, value in ((icp_module, "DEFAULT_MAX_ITERATIONS", 7),
                               (method, "DEFAULT_POLICY", replace(method.DEFAULT_POLICY,
                                                                  max_rms_mm=9.0))):
        with monkeypatch.context() as m:
            m.setattr(where, name, value)
            with pytest.raises(KneenavError, match="other registration defaults"):
                cohort_study(entries, atlas, store=store, **kw)
    # results of other kneenav code (the version string unchanged): refused, saying so
    from kneenav.evaluation import provenance

    with monkeypatch.context() as m:
        m.setattr(provenance, "code_fingerprint", lambda: "0123456789abcdef")
        with pytest.raises(KneenavError, match="other kneenav code.*now 0123456789abcdef"):
            cohort_study(entries, atlas, store=store, **kw)
    # identical settings: resumed, identical
    again = cohort_study(entries, atlas, store=store, **kw)
    pd.testing.assert_frame_equal(again.results, first.results)
    assert len(ResultStore(store)) == 2


def test_patient_landmarks_detected_once_per_patient(manifest, tmp_path, monkeypatch):
    import kneenav.anatomy as anatomy

    entries, atlas = _entries_atlas(manifest)
    entries = [replace(e, landmarks=None) for e in entries[:4]]
    calls = []
    real = anatomy.detect_landmarks

    def counting(surface, *a, **k):
        calls.append(surface.name)
        return real(surface, *a, **k)

    monkeypatch.setattr(anatomy, "detect_landmarks", counting)
    r = patient_as_atlas_study(entries, "P01", atlas, n_points=200, seed=2, workers=1,
                               progress=False)
    assert len(r.results) == 4  # P02, P03 x 2 atlases; P04 is both atlases' bone
    # each patient once; P04, excluded against every atlas, not at all
    assert sorted(calls) == ["P01", "P02", "P03"]


def test_synthetic_manifest_refuses_another_size_or_seed(tmp_path, femur_dir):
    from kneenav.cohort import synthetic_manifest

    if not femur_dir.is_dir():
        pytest.skip(f"shared femurs not available in {femur_dir}")
    m = synthetic_manifest(tmp_path / "c", 2, 7, directory=femur_dir)
    info = json.loads((m.parent / "cohort.json").read_text())
    assert {k: info[k] for k in ("n", "seed")} == {"n": 2, "seed": 7}
    assert [b["name"] for b in info["bases"]] == ["LHDL_CT_femur_r", "MC22_femur_l",
                                                  "MC22_femur_r"]
    stamp = m.stat().st_mtime_ns
    assert synthetic_manifest(tmp_path / "c", 2, 7, directory=femur_dir) == m  # reused
    assert m.stat().st_mtime_ns == stamp
    for n, seed in ((3, 7), (2, 8)):
        with pytest.raises(KneenavError, match="another configuration.*new --out"):
            synthetic_manifest(tmp_path / "c", n, seed, directory=femur_dir)
    text = m.read_text()
    (m.parent / "cohort.json").unlink()  # cut short by a crash: rebuilt, identically
    with pytest.warns(RuntimeWarning, match="rebuilding a synthetic cohort"):
        assert synthetic_manifest(tmp_path / "c", 2, 7, directory=femur_dir) == m
    assert m.read_text() == text


def test_cohort_summary_is_a_readable_table(manifest, tmp_path):
    entries, atlas = _entries_atlas(manifest)
    c = cohort_study(entries[1:3], atlas, n_points=200, seed=2, workers=1, progress=False)
    text = c.format_summary()
    lines = text.splitlines()
    assert lines[0] == f"atlas {atlas.name} (2 patients)"
    assert lines[1].split() == ["mean", "SD", "min", "max", "n"]
    assert [ln.split()[0] for ln in lines[2:]] == list(TRE_FIELDS)
    assert all(len(ln.split()) == 6 for ln in lines[2:])


def test_one_refused_fit_is_that_patients_outcome_not_the_studys_end(manifest, tmp_path,
                                                                      monkeypatch):
    """Issue 8.8: a refused fit aborted the whole cohort with a message naming no patient.
    Now the patient's record holds the refusal (with its rigid stage) and the study goes on."""
    import kneenav.method.pipeline as pipeline

    entries, atlas = _entries_atlas(manifest)
    entries = entries[1:3]
    victim = entries[0].id
    real = pipeline.next_stage

    def refuse_one(points, surface, rigid, model, **kw):
        if len(points) == 199:  # the victim's points (see below)
            raise KneenavError("affine ICP degenerated: test")
        return real(points, surface, rigid, model, **kw)

    monkeypatch.setattr(pipeline, "next_stage", refuse_one)
    real_digitize = __import__("kneenav.cohort.runner", fromlist=["digitize"]).digitize

    def digitize(surface, lm, n, rng, **kw):
        P = real_digitize(surface, lm, n, rng, **kw)
        return P[:-1] if surface.name == victim else P

    monkeypatch.setattr("kneenav.cohort.runner.digitize", digitize)
    c = cohort_study(entries, atlas, n_points=200, seed=2, workers=1, progress=False)
    df = c.results.set_index("patient")
    assert df.loc[victim, "verdict"] == "rejected"
    assert df.loc[victim, "failure"] == "affine stage refused: affine ICP degenerated: test"
    assert np.isnan(df.loc[victim, "knee_ml_mm"])
    assert np.isfinite(df.loc[victim, "rigid_knee_ml_mm"])
    other = entries[1].id
    assert df.loc[other, "verdict"] == "accepted" and np.isfinite(df.loc[other, "knee_ml_mm"])


def test_dask_cohort_sends_the_atlas_once_per_worker(manifest):
    """Issue 12: on a dask cluster the atlas mesh is scattered to every worker once and each
    job carries only its key; the records are those of a local run."""
    distributed = pytest.importorskip("dask.distributed")
    import pickle

    from kneenav.cohort.runner import CohortJob
    from kneenav.evaluation import MeshData

    entries, atlas = _entries_atlas(manifest)
    entries = entries[:2]
    kw = dict(n_points=150, seed=3, progress=False)
    local = cohort_study(entries, atlas, workers=1, **kw)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        dask = cohort_study(entries, atlas, scheduler=client, **kw)
    cols = ["patient", "atlas", *TRE_FIELDS, "rms_mm", "verdict"]
    pd.testing.assert_frame_equal(dask.results[cols].sort_values("patient").reset_index(drop=True),
                                  local.results[cols].sort_values("patient").reset_index(drop=True))
    # what a task carries: the atlas as its key only
    from kneenav.cohort.runner import AtlasData

    mesh = MeshData.from_surface(atlas.surface)
    patient = MeshData(np.zeros((3, 3)), np.array([[0, 1, 2]]), "p", "patient-key")
    job = CohortJob(entries[0], patient, None, (AtlasData("a", mesh, atlas.landmarks, "fp"),), 3)
    light = job.without_shared()
    assert len(pickle.dumps(light)) < len(pickle.dumps(job)) / 2
    assert light.atlases[0].mesh.is_ref and light.shared_meshes()[0].key == mesh.key
    fresh = MeshData(np.zeros((3, 3)), np.zeros((1, 3), np.int64), "x", "no-such-key").ref()
    with pytest.raises(KneenavError, match="sent to the workers once"):
        fresh.surface()


def test_summary_leaves_out_and_names_rejected_registrations():
    """Regression (review 3): a rejected registration's errors went into the mean and SD."""
    from kneenav.cohort.runner import CohortStudy
    from kneenav.evaluation.stats import summary_table

    rows = [dict(atlas="A", patient=f"P0{i}", verdict="accepted", verdict_reasons=None,
                 **dict.fromkeys(TRE_FIELDS, 1.0)) for i in range(1, 4)]
    rows.append(dict(atlas="A", patient="P09", verdict="rejected",
                     verdict_reasons="implausible scales 1.30", **dict.fromkeys(TRE_FIELDS, 40.0)))
    df = pd.DataFrame(rows)
    c = CohortStudy(results=df, summary=summary_table(df, by="atlas"))
    t = c.summary_blocks()["A"]
    assert (t["mean"] == 1.0).all() and (t["n"] == 3).all()
    head = c.format_summary().splitlines()[0]
    assert "3 accepted patients; 1 rejected" in head and "P09: implausible scales 1.30" in head
    assert c.rejected() == {"A": [("P09", "implausible scales 1.30")]}
