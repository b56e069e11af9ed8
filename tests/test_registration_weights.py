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
from kneenav.registration.scaled import ScaledRigidModel, axis_scales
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


def test_a_scaled_fit_composed_about_an_earlier_rigid_pose(femur):
    """``about``: started at another scaled and turned pose, the fit is still
    ``[diag(s) R | t] @ about`` and reaches the exact pose (RMS ~0). Composed about its own
    start instead, the same start cannot reach it: diag(s) R diag(c) Rz is no such pose."""
    S, C, _ = femur
    T = _pose([0.02, -0.01, 0.01], [1.0, -1.0, 0.5], (1.04, 0.97, 1.02))
    P = apply(invert(T), C[::3])
    rigid = _pose([0.02, -0.01, 0.01], [1.0, -1.0, 0.5])
    start = _pose([0, 0, np.radians(6.0)], [0.5, 0.0, 0.0], (1.10, 0.90, 1.0)) @ rigid
    res = icp(P, S, init=start, max_iterations=400, tolerance=1e-12,
              model=ScaledRigidModel(about=rigid))
    assert res.rms < 1e-3
    L = res.transform @ invert(rigid)
    s = np.linalg.norm(L[:3, :3], axis=1)
    R = L[:3, :3] / s[:, None]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)  # diag(s) R: no shear
    np.testing.assert_allclose(axis_scales(res.transform, rigid), (1.04, 0.97, 1.02), atol=1e-3)
    plain = icp(P, S, init=start, max_iterations=400, tolerance=1e-12,
                model=ScaledRigidModel())
    assert plain.rms > 10 * res.rms + 0.05


def test_about_must_be_rigid_and_shows_in_the_repr():
    with pytest.raises(KneenavError, match="rigid pose"):
        ScaledRigidModel(about=np.diag([1.1, 1.0, 1.0, 1.0]))
    assert "about=" in repr(ScaledRigidModel(about=np.eye(4)))


def test_weighted_plane_steps_are_the_weighted_least_squares(knee):
    """A plane step with integer weights equals the step of the points repeated (rigid,
    damped rigid, scaled), so no fitter drops its weights from the point-to-plane solve."""
    from kneenav.registration.icp import closest_normals

    S, C, _ = knee
    rng = np.random.default_rng(8)
    idx = rng.choice(len(C), 200, replace=False)
    X = C[idx] + rng.normal(scale=0.5, size=(200, 3))
    k = rng.integers(1, 6, 200)
    # near the optimum, so no step is shortened (the shortening measures unweighted moves)
    T = _pose([0.002, -0.003, 0.001], [0.05, -0.04, 0.02])
    sq, tri, Q = S.closest_raw(np.ascontiguousarray(apply(T, X)))
    N = closest_normals(apply(T, X), Q, S.face_normals[tri])
    rep = np.repeat(np.arange(200), k)
    for model in (RIGID, DAMPED_RIGID, ScaledRigidModel((True, False, False))):
        fw = model.fitter(X, np.eye(4))
        fw.weigh(k / k.sum(), model.name)
        fr = model.fitter(X[rep], np.eye(4))
        a = fw.plane_step(T, X, Q, N)
        b = fr.plane_step(T, X[rep], Q[rep], N[rep])
        np.testing.assert_allclose(a, b, atol=1e-9, err_msg=repr(model))
        u = model.fitter(X, np.eye(4)).plane_step(T, X, Q, N)  # unweighted: another step
        assert np.abs(u - a).max() > 1e-6, repr(model)


def test_weight_on_a_degenerate_subset_is_refused(knee):
    """Regression (review): weights concentrated on collinear points fitted anything."""
    S, C, _ = knee
    P = C[:300].copy()
    w = np.zeros(len(P))
    w[:3] = 1.0
    P[:3] = P[0] + np.outer([0.0, 1.0, 2.0], [1.0, 0.0, 0.0])  # three points on a line
    with pytest.raises(KneenavError, match="collinear"):
        icp(P, S, weights=w)
