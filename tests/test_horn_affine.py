"""Closed-form solvers: Horn's quaternion method and the QR affine fit."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kneenav import KneenavError, affine_fit, horn
from kneenav import transforms as tf


def _svd_reference(a, b, w=None):
    """Kabsch/Umeyama rigid fit by SVD, the textbook alternative to Horn."""
    w = np.full(len(a), 1.0 / len(a)) if w is None else w / w.sum()
    ca, cb = w @ a, w @ b
    H = ((a - ca) * w[:, None]).T @ (b - cb)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return tf.from_rotation_translation(R, cb - R @ ca)


@pytest.mark.parametrize("seed", range(5))
def test_horn_matches_svd(seed):
    rng = np.random.default_rng(seed)
    a = rng.normal(scale=40, size=(50, 3)) + [100, 250, -800]
    T = tf.from_rotation_translation(Rotation.random(random_state=seed).as_matrix(), [5, -3, 2])
    b = tf.apply(T, a) + rng.normal(scale=0.5, size=a.shape)
    w = rng.random(50) + 0.1
    np.testing.assert_allclose(horn(a, b), _svd_reference(a, b), atol=1e-9)
    np.testing.assert_allclose(horn(a, b, weights=w), _svd_reference(a, b, w), atol=1e-9)


def test_horn_exact_and_scaled():
    rng = np.random.default_rng(7)
    a = rng.normal(size=(20, 3)) * 30
    T = tf.rotation_about_axis([1, 2, 3], 40, [10, 0, 0])
    np.testing.assert_allclose(horn(a, tf.apply(T, a)), T, atol=1e-9)
    S = T.copy()
    S[:3, :3] *= 1.07
    Ts = horn(a, tf.apply(S, a), scale=True)
    np.testing.assert_allclose(Ts, S, atol=1e-9)
    assert not np.allclose(horn(a, tf.apply(S, a)), S)  # no surprise scaling by default


def test_horn_never_reflects():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(30, 3)) * 20
    b = a * [-1, 1, 1]  # mirror image: the best orthogonal map would be a reflection
    T = horn(a, b)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-12)
    assert tf.is_rigid(T)


def test_horn_errors():
    a = np.random.default_rng(0).normal(size=(10, 3))
    with pytest.raises(KneenavError, match="at least 3"):
        horn(a[:2], a[:2])
    with pytest.raises(KneenavError, match="pair up"):
        horn(a, a[:5])
    line = np.outer(np.arange(10.0), [1, 2, 3])
    with pytest.raises(KneenavError, match="collinear"):
        horn(line, line)
    bad = a.copy()
    bad[3, 1] = np.nan
    with pytest.raises(KneenavError, match="NaN"):
        horn(bad, a)
    with pytest.raises(KneenavError, match="weights"):
        horn(a, a, weights=-np.ones(10))


def test_affine_fit_exact_from_ten_points():
    rng = np.random.default_rng(11)
    a = rng.normal(size=(10, 3)) * 30 + [120, 260, -830]
    T = np.eye(4)
    T[:3, :3] = np.diag([0.9, 1.1, 1.05]) + 0.05 * rng.uniform(-1, 1, (3, 3))
    T[:3, 3] = [4, -7, 12]
    np.testing.assert_allclose(affine_fit(a, tf.apply(T, a)), T, atol=1e-9)


def test_affine_fit_rank_deficiency_is_an_error():
    rng = np.random.default_rng(2)
    plane = np.c_[rng.normal(size=(20, 2)) * 30, np.full(20, 5.0)]
    with pytest.raises(KneenavError, match="coplanar"):
        affine_fit(plane, plane)
    tilted = tf.apply(tf.rotation_about_axis([1, 1, 0], 33), plane)
    with pytest.raises(KneenavError, match="coplanar"):
        affine_fit(tilted, tilted)
    pts = rng.normal(size=(3, 3))
    with pytest.raises(KneenavError, match="at least 4"):
        affine_fit(pts, pts)
