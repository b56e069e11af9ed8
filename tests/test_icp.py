"""ICP on the real LHDL femur: recovery of known rigid and affine motions, monotone RMS."""

from __future__ import annotations

import numpy as np
import pytest

from kneenav import KneenavError, RegistrationResult, affine_icp, register, rigid_icp
from kneenav import transforms as tf


def _truth(rng, center):
    """A known data -> atlas rigid motion (deg-sized rotation, mm-sized shift)."""
    T = tf.rotation_about_axis(tf.random_unit_vector(rng), rng.uniform(5, 40), center)
    T[:3, 3] += rng.uniform(-20, 20, 3)
    return T


def test_rigid_recovers_known_pose_in_20_random_trials(atlas_surface, distal_points):
    P = distal_points
    knee = P.mean(axis=0)
    for trial in range(20):
        rng = np.random.default_rng(100 + trial)
        T_true = _truth(rng, knee)  # maps data -> atlas
        data = tf.apply(tf.invert(T_true), P)
        init = tf.perturbation(rng, knee, 15.0, 10.0) @ T_true
        r = register(data, atlas_surface, init, model="rigid")
        E = r.transform @ tf.invert(T_true)  # identity if exact
        assert r.converged and r.is_rigid
        assert tf.rotation_angle_deg(E) < 0.05, trial
        assert np.abs(tf.apply(E, P) - P).max() < 0.05, trial


def test_affine_icp_undoes_a_known_affine(atlas_surface, distal_points):
    P = distal_points
    knee = P.mean(axis=0)
    for trial in range(3):
        rng = np.random.default_rng(200 + trial)
        A = np.diag(rng.uniform(0.9, 1.1, 3))
        off = rng.uniform(-0.05, 0.05, (3, 3))
        np.fill_diagonal(off, 0.0)
        A = A + off
        D = tf.from_rotation_translation(A, knee - A @ knee)  # distortion about the knee
        data = tf.apply(D, P)
        r = register(data, atlas_surface, None, model="affine")
        assert r.rms < 0.05
        assert np.linalg.norm(r.apply(data) - P, axis=1).max() < 0.1
        assert r.scales.max() > 1.0 + 1e-3 or r.scales.min() < 1.0 - 1e-3
        assert r.rigid_stage is not None and r.rigid_stage.is_rigid


def test_noise_floor(atlas_surface, distal_faces):
    rng = np.random.default_rng(5)
    P = atlas_surface.sample(1000, rng, distal_faces)
    noisy = P + rng.normal(scale=0.3, size=P.shape)
    init = tf.perturbation(rng, P.mean(0), 15.0, 10.0)
    r = register(noisy, atlas_surface, init, model="rigid")
    assert abs(r.rms - 0.3) < 0.03
    ra = register(noisy, atlas_surface, init)
    assert ra.rms <= r.rms + 1e-9 and abs(ra.rms - 0.3) < 0.03


@pytest.mark.parametrize("accelerate", ["plane", "besl-mckay", None])
@pytest.mark.parametrize("fn", [rigid_icp, affine_icp])
def test_rms_never_increases(atlas_surface, distal_points, fn, accelerate):
    P = distal_points[::3]
    knee = P.mean(axis=0)
    for trial in range(6):
        rng = np.random.default_rng(300 + trial)
        data = P + rng.normal(scale=0.5, size=P.shape)
        init = tf.perturbation(rng, knee, rng.uniform(5, 25), rng.uniform(0, 15))
        r = fn(data, atlas_surface, init, accelerate=accelerate, max_iterations=60)
        h = np.array(r.rms_history)
        assert (np.diff(h) <= 1e-9 * h[:-1]).all(), np.diff(h).max()
        assert r.rms == h[-1]


def test_trimmed_icp_rejects_outliers_and_stays_monotone(atlas_surface, distal_points):
    rng = np.random.default_rng(9)
    P = distal_points
    data = P.copy()
    data[:60] += rng.normal(scale=15.0, size=(60, 3))  # 10% stray stylus touches
    init = tf.perturbation(rng, P.mean(0), 10.0, 5.0)
    plain = rigid_icp(data, atlas_surface, init)
    trimmed = rigid_icp(data, atlas_surface, init, trim_fraction=0.85)
    e_plain = tf.rotation_angle_deg(plain.transform)
    e_trim = tf.rotation_angle_deg(trimmed.transform)
    assert e_trim < 0.2 and e_trim < e_plain
    assert trimmed.n_correspondences == int(np.ceil(0.85 * len(P)))
    assert (np.diff(trimmed.rms_history) <= 1e-9).all()


def test_not_converged_is_reported(atlas_surface, distal_points):
    init = tf.perturbation(np.random.default_rng(0), distal_points.mean(0), 15, 10)
    r = rigid_icp(distal_points, atlas_surface, init, max_iterations=2)
    assert not r.converged and r.iterations == 2 and len(r.rms_history) == 3


def test_result_round_trip_and_inverse(atlas_surface, distal_points, tmp_path):
    init = tf.perturbation(np.random.default_rng(1), distal_points.mean(0), 10, 5)
    r = register(distal_points, atlas_surface, init)
    r.to_json(tmp_path / "r.json")
    back = RegistrationResult.from_json(tmp_path / "r.json")
    np.testing.assert_allclose(back.transform, r.transform)
    assert back.rms == r.rms and back.rms_history == r.rms_history
    assert back.rigid_stage is not None and back.rigid_stage.model == "rigid"
    q = r.apply(distal_points[:5])
    np.testing.assert_allclose(tf.apply(r.inverse(), q), distal_points[:5], atol=1e-9)
    with pytest.raises(KneenavError):
        RegistrationResult.from_json('{"transform": 1}')
    with pytest.raises(KneenavError, match="not found"):
        RegistrationResult.from_json(tmp_path / "missing.json")


@pytest.mark.parametrize("accelerate", ["plane", "besl-mckay", None])
@pytest.mark.parametrize("rejection", [{}, {"trim_fraction": 0.9}, {"max_distance_mm": 3.0}])
def test_rms_never_increases_from_a_scaled_start(atlas_surface, distal_points, accelerate,
                                                 rejection):
    """The method's initial alignment scales ML/AP: the rigid stage must still descend."""
    P = distal_points[::2]
    knee = P.mean(axis=0)
    S = np.diag([1.08, 0.95, 1.0, 1.0])
    for trial in range(3):
        rng = np.random.default_rng(400 + trial)
        init = tf.perturbation(rng, knee, 12.0, 6.0) @ S
        r = rigid_icp(P, atlas_surface, init, accelerate=accelerate, max_iterations=300,
                      **rejection)
        h = np.array(r.rms_history)
        assert (np.diff(h) <= 1e-12).all(), (trial, np.diff(h).max())
        assert r.rms == h[-1] and tf.is_rigid(r.update)
        if accelerate is not None:  # accelerated: as good as plain ICP run to convergence
            plain = rigid_icp(P, atlas_surface, init, accelerate=None, max_iterations=300,
                              **rejection)
            assert r.rms <= plain.rms + 0.02


def test_points_in_metres_are_refused(atlas_surface, distal_points):
    with pytest.raises(KneenavError, match="metres"):
        register(distal_points / 1000.0, atlas_surface)
    with pytest.raises(KneenavError, match="different units"):
        register(distal_points * 1000.0, atlas_surface)


def test_one_repeated_point_is_not_called_metres(atlas_surface, distal_points):
    """Review finding: a file of one point repeated was told to multiply by 1000."""
    same = np.repeat(distal_points[:1], 50, axis=0)
    with pytest.raises(KneenavError, match="all the same point") as e:
        register(same, atlas_surface)
    assert "metres" not in str(e.value)


def test_degenerate_affine_is_refused():
    """A cloud above a flat plate: the affine could flatten it onto the plate, RMS ~0."""
    import trimesh

    from kneenav import Surface

    plate = trimesh.creation.box(extents=[300.0, 300.0, 40.0])
    surface = Surface(plate.vertices, plate.faces)
    cloud = np.random.default_rng(0).uniform([-20, -20, 30], [20, 20, 60], size=(200, 3))
    with pytest.raises(KneenavError, match="degenerated"):
        affine_icp(cloud, surface)


def test_input_errors(atlas_surface, distal_points):
    P = distal_points
    bad = P.copy()
    bad[10] = [np.inf, 0, 0]
    with pytest.raises(KneenavError, match="NaN or inf"):
        register(bad, atlas_surface)
    with pytest.raises(KneenavError, match="shape"):
        register(P[:, :2], atlas_surface)
    with pytest.raises(KneenavError, match="at least 3"):
        rigid_icp(P[:2], atlas_surface)
    with pytest.raises(KneenavError, match="at least 4"):
        affine_icp(P[:3], atlas_surface)
    flat = P.copy()
    flat[:, 2] = flat[:, 2].mean()
    with pytest.raises(KneenavError, match="coplanar"):
        affine_icp(flat, atlas_surface)
    with pytest.raises(KneenavError, match="4 x 4"):
        register(P, atlas_surface, np.eye(3))
    with pytest.raises(KneenavError, match="not invertible"):
        register(P, atlas_surface, np.diag([1.0, 1.0, 0.0, 1.0]))
    with pytest.raises(KneenavError, match="model"):
        register(P, atlas_surface, model="similarity")
    with pytest.raises(KneenavError, match="correspondence"):
        rigid_icp(P + [0, 0, 500.0], atlas_surface, max_distance_mm=1.0)
    with pytest.raises(KneenavError, match="Surface"):
        register(P, "LHDL_CT_femur_r.ply")


def test_rigid_stage_from_a_scaled_start_is_itself_rigid(atlas_surface, distal_points):
    knee = distal_points.mean(0)
    S = np.diag([1.08, 0.95, 1.0, 1.0])
    init = tf.perturbation(np.random.default_rng(4), knee, 10, 5) @ S
    r = rigid_icp(distal_points, atlas_surface, init)
    assert not r.is_rigid  # the start scaled AP/ML, and the whole transform keeps that
    assert tf.is_rigid(r.update)
    np.testing.assert_allclose(r.update_scales, 1.0, atol=1e-9)
    np.testing.assert_allclose(r.transform, r.update @ init, atol=1e-9)


def test_mirrored_start_registers_and_stays_mirrored(atlas_surface, distal_points):
    """A left patient registered to a right atlas through a reflecting initial alignment."""
    knee = distal_points.mean(0)
    M = np.diag([-1.0, 1.0, 1.0, 1.0])
    M[0, 3] = 2 * knee[0]  # reflect across the plane x = knee_x
    data = tf.apply(M, distal_points)  # the "left" femur's points
    init = tf.perturbation(np.random.default_rng(8), knee, 10, 5) @ M
    for accelerate in ("plane", None):
        r = register(data, atlas_surface, init, accelerate=accelerate)
        assert np.linalg.det(r.transform[:3, :3]) < 0
        assert r.rms < 0.01 and tf.is_rigid(r.rigid_stage.update)
        assert np.abs(r.apply(data) - distal_points).max() < 0.05
