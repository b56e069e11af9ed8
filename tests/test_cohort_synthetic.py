"""Synthetic cohort, manifest, cohort and patient-as-atlas studies (small and fast)."""

from __future__ import annotations

import json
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
    assert len(c.results) == 4 and set(TRE_FIELDS) <= set(c.results.columns)
    assert (c.results["rms_mm"] < 3.0).all()
    paths = c.save(tmp_path)
    assert pd.read_parquet(paths["parquet"]).shape == c.results.shape
    again = cohort_study(entries, atlas, store=tmp_path / "r.jsonl", **kw)  # all resumed
    pd.testing.assert_frame_equal(again.results, c.results)
    r = patient_as_atlas_study(entries, "P03", atlas, store=tmp_path / "r.jsonl", **kw)
    assert set(r.results["atlas"]) == {atlas.name, "patient-P03"}
    assert "P03" not in set(r.results["patient"])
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


def test_cohort_resume_refuses_another_configuration(manifest, tmp_path):
    entries, atlas = _entries_atlas(manifest)
    entries = entries[:2]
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
    # identical settings: resumed, identical
    again = cohort_study(entries, atlas, store=store, **kw)
    pd.testing.assert_frame_equal(again.results, first.results)
    assert len(ResultStore(store)) == 2


def test_patient_landmarks_detected_once_per_patient(manifest, tmp_path, monkeypatch):
    import kneenav.anatomy as anatomy

    entries, atlas = _entries_atlas(manifest)
    entries = [replace(e, landmarks=None) for e in entries[:3]]
    calls = []
    real = anatomy.detect_landmarks

    def counting(surface, *a, **k):
        calls.append(surface.name)
        return real(surface, *a, **k)

    monkeypatch.setattr(anatomy, "detect_landmarks", counting)
    r = patient_as_atlas_study(entries, "P02", atlas, n_points=200, seed=2, workers=1,
                               progress=False)
    assert len(r.results) == 4  # 2 patients x 2 atlases
    assert sorted(calls) == ["P01", "P02", "P03"]  # each patient once


def test_synthetic_manifest_refuses_another_size_or_seed(tmp_path, femur_dir):
    from kneenav.cohort import synthetic_manifest

    if not femur_dir.is_dir():
        pytest.skip(f"shared femurs not available in {femur_dir}")
    m = synthetic_manifest(tmp_path / "c", 2, 7, directory=femur_dir)
    info = json.loads((m.parent / "cohort.json").read_text())
    assert info == {"n": 2, "seed": 7}
    stamp = m.stat().st_mtime_ns
    assert synthetic_manifest(tmp_path / "c", 2, 7, directory=femur_dir) == m  # reused
    assert m.stat().st_mtime_ns == stamp
    for n, seed in ((3, 7), (2, 8)):
        with pytest.raises(KneenavError, match="another configuration.*new --out"):
            synthetic_manifest(tmp_path / "c", n, seed, directory=femur_dir)
    (m.parent / "cohort.json").unlink()  # a cohort of unknown origin is not reused either
    with pytest.raises(KneenavError, match="unknown size and seed"):
        synthetic_manifest(tmp_path / "c", 2, 7, directory=femur_dir)


def test_cohort_summary_is_a_readable_table(manifest, tmp_path):
    entries, atlas = _entries_atlas(manifest)
    c = cohort_study(entries[:2], atlas, n_points=200, seed=2, workers=1, progress=False)
    text = c.format_summary()
    lines = text.splitlines()
    assert lines[0] == f"atlas {atlas.name} (2 patients)"
    assert lines[1].split() == ["mean", "SD", "min", "max", "n"]
    assert [ln.split()[0] for ln in lines[2:]] == list(TRE_FIELDS)
    assert all(len(ln.split()) == 6 for ln in lines[2:])
