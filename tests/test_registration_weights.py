"""Point weights in ICP (a mesh's face centres weighted by area): the fit is the weighted
least squares, an integer weight counts as that many copies of a point, uniform weights
change nothing, and every misuse is one KneenavError."""

import fast_simplification
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kneenav import Surface, load_default_atlas
from kneenav.errors import KneenavError
from kneenav.registration import AFFINE, RIGID, icp
from kneenav.registration.damped import DAMPED_RIGID
from kneenav.registration.scaled import ScaledRigidModel, axis_scales, scaled_rigid_fit
from kneenav.transforms import apply, invert

MODELS = [RIGID, DAMPED_RIGID, ScaledRigidModel(), ScaledRigidModel((True, False, False))]


@pytest.fixture(scope="module")
def femur():
    """The embedded atlas, decimated (fast), its face centres and areas."""
    A = load_default_atlas().surface
    V, F = fast_simplification.simplify(A.vertices, A.faces, 0.9)
    S = Surface(V, F, check_units=False, drop_degenerate=True)
    return S, S.mesh.triangles_center, S.mesh.area_faces


@pytest.fixture(scope="module")
def knee(femur):
    """Its distal 80 mm (a patch constrains a rigid pose or one scale, not three)."""
    S, c, area = femur
    keep = c[:, 2] < S.vertices[:, 2].min() + 80.0
    return S, c[keep], area[keep]


def _data(model, knee, femur):
    return femur if not model.rigid and model.free_axes == (True, True, True) else knee


def _pose(rotvec, t, scales=(1.0, 1.0, 1.0)):
    T = np.eye(4)
    T[:3, :3] = np.diag(scales) @ Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


@pytest.mark.parametrize("model", MODELS, ids=lambda m: repr(m))
def test_weighted_icp_recovers_a_known_pose(knee, femur, model):
    S, C, area = _data(model, knee, femur)
    scales = (1.0, 1.0, 1.0) if model.rigid else (
        (1.03, 0.98, 1.01) if model.free_axes == (True, True, True) else (1.02,) * 3)
    T = _pose([0.02, -0.03, 0.01], [1.5, -2.0, 1.0], scales)
    P = apply(invert(T), C)  # exact: every point lies on the surface at T
    start = _pose([0, 0, 0], [0, 0, 0]) if model.rigid else None
    res = icp(P, S, init=start, model=model, weights=area, max_iterations=300,
              tolerance=1e-12)
    assert res.rms < 1e-3
    assert np.abs(apply(res.transform, P) - C).max() < 1e-2
    assert np.all(np.diff(res.rms_history) <= 1e-12)  # the weighted RMS never rises


@pytest.mark.parametrize("model", MODELS[:3], ids=lambda m: repr(m))
def test_an_integer_weight_counts_as_that_many_copies(knee, femur, model):
    S, C, _ = _data(model, knee, femur)
    rng = np.random.default_rng(5)
    idx = rng.choice(len(C), 300, replace=False)
    X = C[idx] + rng.normal(scale=0.6, size=(300, 3))  # off the surface: weights matter
    k = rng.integers(1, 5, 300)
    T0 = _pose([0.01, 0.02, -0.01], [1.0, 0.5, -0.5])
    a = icp(X, S, init=T0, model=model, weights=k, max_iterations=300, tolerance=1e-10)
    b = icp(np.repeat(X, k, axis=0), S, init=T0, model=model, max_iterations=300,
            tolerance=1e-10)
    u = icp(X, S, init=T0, model=model, max_iterations=300, tolerance=1e-10)
    assert abs(a.rms - b.rms) < 1e-6
    assert np.abs(apply(a.transform, X) - apply(b.transform, X)).max() < 1e-3
    # and they are not ignored: the unweighted fit lands elsewhere
    assert np.abs(apply(u.transform, X) - apply(a.transform, X)).max() > 1e-3


def test_uniform_weights_change_nothing(knee):
    S, C, _ = knee
    X = C[::5] + 0.3
    T0 = _pose([0.01, 0.0, 0.02], [0.5, 0.0, 0.0])
    a = icp(X, S, init=T0, model=RIGID, weights=np.full(len(X), 7.0), tolerance=1e-9)
    b = icp(X, S, init=T0, model=RIGID, tolerance=1e-9)
    np.testing.assert_allclose(a.transform, b.transform, atol=1e-9)
    assert abs(a.rms - b.rms) < 1e-9


def test_weight_errors(knee):
    S, C, area = knee
    P = C[:200]
    for bad in (area[:10], -area[:200], np.full(200, np.nan), np.zeros(200)):
        with pytest.raises(KneenavError, match="weights must be 200"):
            icp(P, S, weights=bad)
    with pytest.raises(KneenavError, match="without rejection"):
        icp(P, S, weights=area[:200], trim_fraction=0.8)
    with pytest.raises(KneenavError, match="without rejection"):
        icp(P, S, weights=area[:200], max_distance_mm=5.0)
    with pytest.raises(KneenavError, match="or None"):
        icp(P, S, weights=area[:200], accelerate="besl-mckay")
    for model in (AFFINE, "point-to-plane"):
        with pytest.raises(KneenavError, match="takes no point weights"):
            icp(P, S, model=model, weights=area[:200])


def test_many_pairs_fit_through_their_moments():
    """Above 12 pairs the scaled fit runs on 12 pairs with the same second moments: the
    same least-squares answer as the full system (noisy pairs, free and tied scales)."""
    from kneenav.registration import scaled as sc

    rng = np.random.default_rng(11)
    a = rng.normal(scale=[30, 15, 90], size=(2000, 3))
    T = _pose([0.3, -0.2, 0.5], [5, -3, 20], (1.08, 0.93, 1.02))
    b = apply(T, a) + rng.normal(scale=0.8, size=a.shape)
    w = rng.uniform(0.2, 2.0, len(a))
    for free in ((True, True, True), (True, False, False), (True, True, False)):
        fast = scaled_rigid_fit(a, b, w, free)
        old = sc._MOMENT_POINTS
        try:
            sc._MOMENT_POINTS = 10**9
            full = scaled_rigid_fit(a, b, w, free)
        finally:
            sc._MOMENT_POINTS = old
        np.testing.assert_allclose(fast, full, atol=1e-8)


def test_a_scaled_fit_composed_about_an_earlier_rigid_pose(femur):
    """``about``: started at a scaled pose, composed with the rigid one, the fit reaches
    the same pose as from the rigid start and reports the same scales."""
    S, C, _ = femur
    T = _pose([0.02, -0.01, 0.01], [1.0, -1.0, 0.5], (1.04, 0.97, 1.02))
    P = apply(invert(T), C[::3])
    rigid = _pose([0.02, -0.01, 0.01], [1.0, -1.0, 0.5])
    from_rigid = icp(P, S, init=rigid, model=ScaledRigidModel(), max_iterations=300,
                     tolerance=1e-12)
    again = icp(P, S, init=from_rigid.transform, max_iterations=300, tolerance=1e-12,
                model=ScaledRigidModel(about=rigid))
    assert again.iterations <= 3
    np.testing.assert_allclose(axis_scales(again.transform, rigid),
                               axis_scales(from_rigid.transform, rigid), atol=1e-6)
    np.testing.assert_allclose(axis_scales(again.transform, rigid), (1.04, 0.97, 1.02),
                               atol=1e-3)
