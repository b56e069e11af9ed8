"""Fitting fracture surfaces: uniform subsets, the symmetric refinement, the verdict's checks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from kneenav import KneenavError, Surface
from kneenav.fracture.fracture_fit import (
    FractureSurface,
    refine_symmetric,
    register_fragments,
    uniform_subsample,
)
from kneenav.fracture.reduction import reduction_errors
from kneenav.fracture.reduction_verdict import ReductionPolicy, judge_reduction
from kneenav.transforms import apply, invert, rotation_about_axis


def test_uniform_subsample_is_deterministic_even_and_bounded():
    rng = np.random.default_rng(0)
    # a dense cluster and a sparse spread: a random subset takes mostly the cluster
    P = np.vstack([rng.normal(scale=1.0, size=(4000, 3)), rng.uniform(-20, 20, (1000, 3))])
    idx = uniform_subsample(P, 300)
    assert 250 <= len(idx) <= 300 and len(np.unique(idx)) == len(idx)
    np.testing.assert_array_equal(idx, uniform_subsample(P, 300))
    sparse = np.abs(P).max(axis=1) > 5
    assert sparse[idx].mean() > 0.6 > sparse[rng.choice(len(P), 300, replace=False)].mean()
    np.testing.assert_array_equal(uniform_subsample(P[:10], 300), np.arange(10))


def _face(sign: float) -> FractureSurface:
    """A rough 30 x 30 mm fracture face z = h(x, y); sign = +1: the face of the proximal
    fragment (above it, normals down), -1: the distal one (below it, normals up)."""
    g = np.linspace(-15, 15, 61)
    x, y = np.meshgrid(g, g, indexing="ij")
    z = 1.5 * np.sin(x / 2.3) * np.cos(y / 3.1) + 0.8 * np.sin((x + 2 * y) / 4.0)
    V = np.stack([x.ravel(), y.ravel(), z.ravel()], 1)
    n = len(g)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    F = np.vstack([np.stack([a, a + n, a + 1], 1), np.stack([a + 1, a + n, a + n + 1], 1)])
    if sign < 0:  # the distal face's outward normals point up, towards the proximal one
        F = F[:, ::-1]
    s = Surface(V, F, name="face", check_units=False)
    return FractureSurface(V, s.vertex_normals, np.array([0, 0, -sign]), s)


def _moved(face: FractureSurface, M: np.ndarray) -> FractureSurface:
    V = apply(M, face.surface.vertices)
    s = Surface(V, face.surface.faces, name="moved", check_units=False)
    return FractureSurface(V, s.vertex_normals, M[:3, :3] @ face.axis, s)


@pytest.fixture(scope="module")
def faces():
    M = rotation_about_axis([0.3, -0.5, 0.8], 1.5, [2.0, 1.0, 0.0])
    M[:3, 3] += [0.4, -0.3, 0.5]
    return _face(1.0), _moved(_face(-1.0), M), invert(M)  # proximal, distal, truth


def test_symmetric_refinement_recovers_a_known_motion(faces):
    prox, dist, truth = faces
    T, ref = refine_symmetric(np.eye(4), dist, prox)
    e_mm, e_deg = reduction_errors(T, truth, dist.points)
    assert e_mm < 0.01 and e_deg < 0.02
    assert ref.converged and ref.rms_mm < 0.01
    assert ref.distal_fraction > 0.95 and ref.proximal_fraction > 0.95


@pytest.fixture(scope="module")
def fit(faces):
    prox, dist, _ = faces
    return register_fragments(dist, prox)


def test_register_fragments_is_deterministic_and_judged(faces, fit):
    prox, dist, truth = faces
    a = register_fragments(dist, prox)
    np.testing.assert_array_equal(a.best.transform, fit.best.transform)
    assert reduction_errors(a.best.transform, truth, dist.points)[0] < 0.01
    v = judge_reduction(a, 0.0)
    assert v.accepted and not v.reasons, v.summary()


def test_the_verdict_rejects_each_bad_sign(fit):
    ref = fit.best.refinement

    def with_ref(**kw):
        return replace(fit, best=replace(fit.best, refinement=replace(ref, **kw)))

    assert "RMS 0.90" in " ".join(judge_reduction(with_ref(rms_mm=0.9), 0.0).reasons)
    # the reviewer's 3 mm crop wedge fitted as two fragments: 39% / 47%, 12.6 mm off
    v = judge_reduction(with_ref(distal_fraction=0.39, proximal_fraction=0.47), 0.0)
    assert not v.accepted and "39% of the distal and 47% of the proximal" in v.reasons[0]
    # one face suffices (a correct plan, 0.13 mm / 0.56 deg off, met 90% / 34%)
    assert judge_reduction(with_ref(distal_fraction=0.9, proximal_fraction=0.34), 0.0).accepted
    v = judge_reduction(with_ref(proximal_fraction=0.2, distal_fraction=0.3), 0.0)
    assert not v.accepted and "30% of the distal and 20% of the proximal" in v.reasons[0]
    v = judge_reduction(fit, 0.8)
    assert not v.accepted and "interpenetrate by 0.80" in v.reasons[0]
    rival = replace(fit, rivals=((2, fit.best.score - 0.01, 4.0, 12.0),))
    assert rival.ambiguous
    v = judge_reduction(rival, 0.0)
    assert not v.accepted and v.reasons[0].startswith("ambiguous: start 2")
    lax = ReductionPolicy(reject_ambiguous=False)
    assert judge_reduction(rival, 0.0, policy=lax).accepted
    assert judge_reduction(with_ref(converged=False), 0.0).warnings
    v = judge_reduction(fit, 0.0, touching=0.5)
    assert v.accepted and "50% of the distal fracture surface touched" in v.warnings[0]


def test_a_failed_start_is_recorded_and_scores_are_by_start_id(faces):
    prox, dist, truth = faces
    far = np.eye(4)
    far[:3, 3] = [500.0, 0, 0]  # the faces cannot meet from here
    fit = register_fragments(dist, prox, coarse=False, starts=[far, np.eye(4)])
    assert [k for k, _ in fit.failed] == [0] and fit.failed[0][1]
    assert set(fit.scores) == {1} and fit.best.start == 1
    assert fit.scores[1] == fit.best.score
    with pytest.raises(KneenavError, match="no start pose gave a fit"):
        register_fragments(dist, prox, coarse=False, starts=[far])
