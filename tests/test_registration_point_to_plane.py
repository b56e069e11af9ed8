"""Point-to-plane ICP model: recovers known motions, follows the strategy interface."""

from __future__ import annotations

import numpy as np
import pytest

from kneenav import KneenavError
from kneenav.registration import icp
from kneenav.registration.point_to_plane import POINT_TO_PLANE, point_to_plane_icp
from kneenav.transforms import apply, random_unit_vector, rotation_about_axis, rotation_angle_deg


def _moved(points, rng, deg, mm):
    M = rotation_about_axis(random_unit_vector(rng), deg, points.mean(axis=0))
    M[:3, 3] += mm * random_unit_vector(rng)
    return M


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_known_motion(atlas_surface, distal_points, seed):
    rng = np.random.default_rng(seed)
    M = _moved(distal_points, rng, 5.0, 5.0)
    r = point_to_plane_icp(apply(M, distal_points), atlas_surface)
    assert r.model == "point-to-plane" and r.is_rigid
    E = r.transform @ M
    assert rotation_angle_deg(E) < 0.01
    assert np.linalg.norm(apply(E, distal_points) - distal_points, axis=1).max() < 0.01
    assert all(b <= a for a, b in zip(r.rms_history, r.rms_history[1:], strict=False))


def test_fewer_iterations_than_point_to_point(atlas_surface, distal_points):
    rng = np.random.default_rng(5)
    moved = apply(_moved(distal_points, rng, 5.0, 5.0), distal_points)
    plane = icp(moved, atlas_surface, model=POINT_TO_PLANE, accelerate=None)
    point = icp(moved, atlas_surface, model="rigid", accelerate=None)
    assert plane.iterations < point.iterations
    assert plane.rms <= point.rms + 1e-6


def test_with_rejection_and_init(atlas_surface, distal_points):
    rng = np.random.default_rng(3)
    M = _moved(distal_points, rng, 3.0, 2.0)
    r = point_to_plane_icp(apply(M, distal_points), atlas_surface, trim_fraction=0.9,
                           init=np.eye(4))
    assert rotation_angle_deg(r.transform @ M) < 0.05


def test_errors(atlas_surface):
    with pytest.raises(KneenavError):
        point_to_plane_icp(np.outer(np.arange(40.0), [1.0, 0.5, 0.2]), atlas_surface)
    with pytest.raises(KneenavError, match="at least 6"):
        point_to_plane_icp(np.eye(3) * 30, atlas_surface)
