"""NDT: analytic derivatives, recovery of known rigid motions, errors."""

from __future__ import annotations

import numpy as np
import pytest

from kneenav import KneenavError
from kneenav.registration.ndt import NDTGrid, _step_pose, ndt
from kneenav.transforms import apply, random_unit_vector, rotation_about_axis, rotation_angle_deg


@pytest.fixture(scope="module")
def clouds(atlas_surface, distal_faces):
    rng = np.random.default_rng(7)
    model = atlas_surface.sample(15000, rng, distal_faces)
    data = atlas_surface.sample(1200, rng, distal_faces)  # other samples of the same surface
    return model, data


def test_gradient_and_hessian_are_the_derivatives_of_the_score(clouds):
    model, data = clouds
    grid = NDTGrid(model, 4.0)
    c = data.mean(axis=0)
    _, g, H, _ = grid.derivatives(data, c)

    def score(d):
        return grid.score(apply(_step_pose(d, c), data))

    eps = 1e-6
    E = np.eye(6) * eps
    g_num = np.array([(score(E[k]) - score(-E[k])) / (2 * eps) for k in range(6)])
    H_num = np.array([[(score(E[k] + E[m]) - score(E[k] - E[m]) - score(E[m] - E[k])
                        + score(-E[k] - E[m])) / (4 * eps**2) for m in range(6)]
                      for k in range(6)])
    np.testing.assert_allclose(g, g_num, rtol=1e-4, atol=1e-6 * np.abs(g).max())
    np.testing.assert_allclose(H, H_num, atol=1e-4 * np.abs(H).max())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_known_motion(clouds, seed):
    model, data = clouds
    rng = np.random.default_rng(seed)
    c = data.mean(axis=0)
    M = rotation_about_axis(random_unit_vector(rng), 8.0, c)
    M[:3, 3] += 5.0 * random_unit_vector(rng)
    r = ndt(apply(M, data), model)
    assert r.model == "ndt" and r.converged
    E = r.transform @ M  # identity when the motion is undone
    assert rotation_angle_deg(E) < 0.2
    assert np.linalg.norm(apply(E, data) - data, axis=1).mean() < 0.15
    assert r.rms < r.rms_history[0]


def test_starts_from_init(clouds):
    model, data = clouds
    M = rotation_about_axis([0, 0, 1.0], 6.0, data.mean(axis=0))
    r = ndt(apply(M, data), model, init=np.linalg.inv(M))
    assert rotation_angle_deg(r.transform @ M) < 0.2
    np.testing.assert_allclose(r.init, np.linalg.inv(M))


def test_errors(clouds):
    model, data = clouds
    with pytest.raises(KneenavError, match="cells_mm"):
        ndt(data, model, cells_mm=(0.0,))
    with pytest.raises(KneenavError, match="outlier_ratio"):
        ndt(data, model, outlier_ratio=1.0)
    with pytest.raises(KneenavError, match="no 2 mm cell"):
        ndt(data, model[::1000], cells_mm=(2.0,))
    with pytest.raises(KneenavError, match="collinear"):
        ndt(np.outer(np.arange(10.0), [1, 2, 3]), model)
