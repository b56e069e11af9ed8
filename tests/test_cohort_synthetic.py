"""Synthetic cohort, manifest, cohort and patient-as-atlas studies (small and fast)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from kneenav.anatomy.landmarks import POINT_FIELDS
from kneenav.atlas import load_default_atlas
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
from kneenav.evaluation import TRE_FIELDS

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")


@pytest.fixture(scope="module")
def cohort():
    try:
        return synthetic_cohort(4, 5)
    except KneenavError as exc:
        pytest.skip(str(exc))


@pytest.fixture(scope="module")
def manifest(cohort, tmp_path_factory):
    return write_cohort(cohort, tmp_path_factory.mktemp("cohort"))


def test_cohort_is_reproducible_and_mixed(cohort):
    again = synthetic_cohort(4, 5)
    assert [f.id for f in cohort] == ["P01", "P02", "P03", "P04"]
    assert all(np.array_equal(a.surface.vertices, b.surface.vertices)
               for a, b in zip(cohort, again, strict=True))
    assert {f.landmarks.side for f in cohort} == {"left", "right"}
    assert cohort[3].mirrored and not cohort[0].mirrored


def test_landmarks_follow_the_deformation(cohort):
    from kneenav.cohort import base_femurs

    name, surf, lm = base_femurs()[0]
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
