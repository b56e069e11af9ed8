"""The 9-DOF scaled-rigid model: closed-form recovery, ICP recovery, monotone RMS, errors."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kneenav import Surface
from kneenav.errors import KneenavError
from kneenav.registration import icp, register
from kneenav.registration.scaled import SCALED, ScaledRigidModel, axis_scales, scaled_rigid_fit
from kneenav.transforms import apply, invert


def _T(rng, scales):
    T = np.eye(4)
    T[:3, :3] = np.asarray(scales)[:, None] * Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-50, 50, 3)
    return T


def test_recovers_known_9dof_transform():
    rng = np.random.default_rng(0)
    for scales in ([1.1, 0.9, 1.05], [0.7, 1.3, 1.0], [1.0, 1.0, 1.0]):
        T = _T(rng, scales)
        a = rng.normal(scale=[40, 20, 100], size=(300, 3))
        b = apply(T, a)
        est = scaled_rigid_fit(a, b)
        assert np.abs(apply(est, a) - b).max() < 1e-3
        np.testing.assert_allclose(axis_scales(est), scales, atol=1e-8)
        w = rng.uniform(0.1, 1.0, len(a))
        assert np.abs(apply(scaled_rigid_fit(a, b, w), a) - b).max() < 1e-3


def test_tied_axis_takes_the_mean_scale():
    rng = np.random.default_rng(4)
    T = _T(rng, [1.1, 0.9, np.sqrt(1.1 * 0.9)])
    a = rng.normal(scale=[40, 20, 100], size=(300, 3))
    est = scaled_rigid_fit(a, apply(T, a), free_axes=(True, True, False))
    assert np.abs(apply(est, a) - apply(T, a)).max() < 1e-3
    T2 = _T(rng, [1.1, 0.9, 1.3])  # a z scale it may not fit
    est2 = scaled_rigid_fit(a, apply(T2, a), free_axes=(True, True, False))
    sc = axis_scales(est2)
    assert sc[2] == pytest.approx(np.sqrt(sc[0] * sc[1]))
    assert ScaledRigidModel((True, True, False)).free_axes == (True, True, False)
    with pytest.raises(AttributeError):
        SCALED.free_axes = (False, False, False)
    with pytest.raises(KneenavError, match="free_axes"):
        ScaledRigidModel((False, False, False))


def test_least_squares_with_noise_beats_similarity():
    rng = np.random.default_rng(1)
    T = _T(rng, [1.2, 0.85, 1.0])
    a = rng.normal(scale=[40, 30, 80], size=(500, 3))
    b = apply(T, a) + rng.normal(scale=0.5, size=a.shape)
    est = scaled_rigid_fit(a, b)
    from kneenav import horn

    sim = horn(a, b, scale=True)
    assert np.sum((apply(est, a) - b) ** 2) < np.sum((apply(sim, a) - b) ** 2)
    np.testing.assert_allclose(axis_scales(est), [1.2, 0.85, 1.0], atol=0.01)


def test_icp_recovers_scaled_pose(atlas_surface):
    import fast_simplification

    V, F = fast_simplification.simplify(atlas_surface.vertices, atlas_surface.faces, 0.8)
    S = Surface(V, F)
    rng = np.random.default_rng(2)
    T_true = _T(rng, [1.06, 0.95, 1.03])
    P = apply(invert(T_true), S.sample(800, rng))
    # a rigid start: the true rotation, no scales, turned by ~2 deg about the bone's centre
    c = apply(T_true, P).mean(axis=0)
    T_start = np.eye(4)
    T_start[:3, :3] = Rotation.from_rotvec([0.03, -0.02, 0.02]).as_matrix() @ (
        T_true[:3, :3] / axis_scales(T_true)[:, None])
    T_start[:3, 3] = c - T_start[:3, :3] @ P.mean(axis=0)
    res = icp(P, S, init=T_start, model=SCALED, max_iterations=300, tolerance=1e-9)
    assert res.model == "scaled"
    assert np.all(np.diff(res.rms_history) <= 1e-12)
    assert res.rms < 0.05
    assert np.abs(apply(res.transform, P) - apply(T_true, P)).max() < 0.3
    np.testing.assert_allclose(axis_scales(res.transform, T_start), [1.06, 0.95, 1.03],
                               atol=5e-3)
    staged = register(P, S, init=T_start, model=ScaledRigidModel())
    assert staged.rigid_stage is not None and staged.rms <= staged.rigid_stage.rms + 1e-12


def test_errors():
    rng = np.random.default_rng(3)
    flat = np.c_[rng.normal(size=(20, 2)), np.zeros(20)]
    with pytest.raises(KneenavError, match="coplanar"):
        scaled_rigid_fit(flat, flat)
    with pytest.raises(KneenavError, match="pair up"):
        scaled_rigid_fit(rng.normal(size=(5, 3)), rng.normal(size=(6, 3)))
    with pytest.raises(KneenavError, match="at least 4"):
        scaled_rigid_fit(rng.normal(size=(3, 3)), rng.normal(size=(3, 3)))
    with pytest.raises(KneenavError, match="weights"):
        scaled_rigid_fit(rng.normal(size=(5, 3)), rng.normal(size=(5, 3)), weights=[-1] * 5)
    with pytest.raises(KneenavError, match="degenerated"):
        SCALED.check_result(np.diag([3.0, 1, 1, 1]), np.eye(4))


def test_tied_scales_get_a_shortened_point_to_plane_step(atlas_surface):
    """With one isotropic scale (a piece of shaft) the point-to-plane proposal exists and
    is shortened to MAX_MOVE_MM instead of being dropped; ICP then converges before its cap
    with a monotone RMS and recovers the scale."""
    import fast_simplification

    from kneenav.registration.damped import MAX_MOVE_MM, shortened

    V, F = fast_simplification.simplify(atlas_surface.vertices, atlas_surface.faces, 0.8)
    S = Surface(V, F)
    rng = np.random.default_rng(5)
    T_true = _T(rng, [1.04, 1.04, 1.04])
    P = apply(invert(T_true), S.sample(600, rng))
    R0 = T_true[:3, :3] / axis_scales(T_true)[:, None]
    T_start = np.eye(4)
    T_start[:3, :3] = Rotation.from_rotvec([0.05, -0.03, 0.04]).as_matrix() @ R0
    T_start[:3, 3] = apply(T_true, P).mean(axis=0) - T_start[:3, :3] @ P.mean(axis=0) + 3.0
    model = ScaledRigidModel((True, False, False))
    fitter = model.fitter(P, T_start)
    sq, tri, C = S.closest_raw(np.ascontiguousarray(apply(T_start, P)))
    T_try = fitter.plane_step(T_start, P, C, S.face_normals[tri])
    assert T_try is not None
    moved = np.sqrt(np.mean(np.sum((apply(T_try, P) - apply(T_start, P)) ** 2, axis=1)))
    assert moved <= MAX_MOVE_MM + 1e-9
    res = icp(P, S, init=T_start, model=model, max_iterations=200, tolerance=1e-9)
    assert res.converged and np.all(np.diff(res.rms_history) <= 1e-12)
    np.testing.assert_allclose(axis_scales(res.transform, T_start), 1.04, atol=5e-3)
    # shortened() leaves a short step alone and cuts a long one to the limit
    far = np.eye(4)
    far[:3, 3] = [30.0, 0.0, 0.0]

    def pose(a):
        return np.eye(4) + a * (far - np.eye(4))

    np.testing.assert_allclose(shortened(lambda a: np.eye(4), np.eye(4), P), np.eye(4))
    d = apply(shortened(pose, np.eye(4), P), P) - P
    assert 0.5 * MAX_MOVE_MM < np.sqrt(np.mean(np.sum(d * d, axis=1))) <= MAX_MOVE_MM


def test_many_pairs_fit_through_their_moments():
    """Above 12 pairs the fit runs on 12 pairs with the same second moments: the same
    least-squares answer as the full system (noisy, weighted pairs; free and tied scales)."""
    from kneenav.registration import scaled as sc

    rng = np.random.default_rng(11)
    a = rng.normal(scale=[30, 15, 90], size=(2000, 3))
    T = _T(rng, [1.08, 0.93, 1.02])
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
        cost = [np.sum(w[:, None] * (apply(X, a) - b) ** 2) for X in (fast, full)]
        assert abs(cost[0] - cost[1]) <= 1e-9 * cost[1]


def test_pairs_no_positive_scale_fits_are_refused():
    """Regression (review): all targets at one point gave log(0) and a crash (numpy's
    LinAlgError) instead of a KneenavError the fracture pipeline can fall back from."""
    rng = np.random.default_rng(12)
    a = rng.normal(scale=20, size=(50, 3))
    with pytest.raises(KneenavError, match="degenerated|diverged"):
        scaled_rigid_fit(a, np.zeros_like(a))
    with pytest.raises(KneenavError, match="diverged"):
        scaled_rigid_fit(a, np.full_like(a, 1e200) * a)
