"""Point-to-plane steps along the closest-point directions (``normals="closest"``): the
same optimum as the face normals' steps, in far fewer iterations on a faceted MRI mesh."""

import numpy as np
import pytest
from conftest import femur_path

from kneenav import Surface
from kneenav.errors import KneenavError
from kneenav.registration import icp
from kneenav.registration.damped import DAMPED_RIGID
from kneenav.registration.icp import closest_normals
from kneenav.registration.scaled import ScaledRigidModel


def test_closest_normals_follow_the_distance_gradient():
    N = np.tile([0.0, 0.0, 1.0], (4, 1))
    C = np.zeros((4, 3))
    X = np.array([[0, 0, 2.0],    # above a face: its normal
                  [3, 0, 4.0],    # beyond an edge or vertex: towards the point
                  [0, 0, 0.0],    # on the surface: the face normal
                  [0, 4, -3.0]])  # below: turned to the face normal's side
    u = closest_normals(X, C, N)
    np.testing.assert_allclose(u, [[0, 0, 1], [0.6, 0, 0.8], [0, 0, 1], [0, -0.8, 0.6]])


@pytest.fixture(scope="module")
def shaft_on_mri_atlas():
    """LHDL's shaft (face centres, areas) on the MC22 right femur (an MRI mesh)."""
    A = Surface.load(femur_path("MC22_femur_r.ply"))
    m = Surface.load(femur_path("LHDL_CT_femur_r.ply")).mesh
    c = m.triangles_center
    z0 = c[:, 2].min()
    keep = np.flatnonzero((c[:, 2] > z0 + 120) & (c[:, 2] < z0 + 220))[::4]
    za = A.vertices[:, 2] - A.vertices[:, 2].min()
    T0 = np.eye(4)
    T0[:3, 3] = A.vertices[(za > 120) & (za < 220)].mean(0) - c[keep].mean(0)
    return A, c[keep], m.area_faces[keep], T0


@pytest.mark.parametrize("model", [DAMPED_RIGID, ScaledRigidModel((True, False, False))],
                         ids=["rigid-damped", "one scale"])
def test_closest_normals_reach_the_optimum_in_fewer_steps(shaft_on_mri_atlas, model):
    A, P, w, T0 = shaft_on_mri_atlas
    face = icp(P, A, init=T0, model=model, weights=w, max_iterations=300, tolerance=1e-9)
    closest = icp(P, A, init=T0, model=model, weights=w, max_iterations=300,
                  tolerance=1e-9, normals="closest")
    assert closest.converged
    assert closest.rms <= face.rms + 1e-6  # as low (lower where the face steps crept)
    assert closest.iterations * 2 < face.iterations or not face.converged
    assert np.all(np.diff(closest.rms_history) <= 1e-12)


def test_unknown_normals_are_refused(shaft_on_mri_atlas):
    A, P, _, T0 = shaft_on_mri_atlas
    with pytest.raises(KneenavError, match="normals must be one of"):
        icp(P, A, init=T0, normals="vertex")
