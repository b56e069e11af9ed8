"""Point-to-plane ICP as a registration model (Chen & Medioni 1992; Low 2004).

Each step minimises the squared distances of the data points to the *tangent planes* at their
exact closest points on the surface, linearised for small angles: the 6-parameter least
squares ``[(x - c) x n, n] [omega; t] = (y - x) . n`` (Zhang et al.'s Eq. 12-17), solved and
re-orthonormalised into a proper rotation, iterated by the ICP loop of
:func:`kneenav.registration.icp` with fresh closest points each time. Sliding along the
surface costs nothing, so it converges in a few steps where point-to-point ICP crawls; the
ICP loop still keeps the pose of lowest closest-point RMS.
"""

from __future__ import annotations

import numpy as np

from ..errors import KneenavError
from ..transforms import apply
from .horn import check_not_collinear
from .icp import icp
from .models import MODELS, Fitter, RegistrationModel, rigid_plane_update
from .result import RegistrationResult

__all__ = ["PointToPlaneModel", "POINT_TO_PLANE", "point_to_plane_icp"]


class _PlaneFitter(Fitter):
    def __init__(self, P: np.ndarray, T0: np.ndarray) -> None:
        self.P = P
        self.T = T0  # the loop's current pose: every step starts from the last one returned

    def fit(self, C: np.ndarray, N: np.ndarray, sel: np.ndarray | None) -> np.ndarray:
        P = self.P if sel is None else self.P[sel]
        if sel is not None:
            C, N = C[sel], N[sel]
        D = rigid_plane_update(apply(self.T, P), C, N)
        if D is None:
            raise KneenavError(
                "point-to-plane ICP: the surface normals at the correspondences do not "
                "constrain a rigid motion (a flat or cylindrical patch); use more of the surface"
            )
        self.T = D @ self.T
        return self.T


class PointToPlaneModel(RegistrationModel):
    """Rigid motion (6 DOF) fitted point-to-plane, linearised, each ICP step."""

    name = "point-to-plane"
    min_points = 6
    rigid = True

    def check_points(self, P: np.ndarray) -> None:
        check_not_collinear(P)

    def fitter(self, P: np.ndarray, T0: np.ndarray) -> Fitter:
        return _PlaneFitter(P, T0)


POINT_TO_PLANE = PointToPlaneModel()
MODELS.setdefault(POINT_TO_PLANE.name, POINT_TO_PLANE)  # register(..., model="point-to-plane")


def point_to_plane_icp(points, surface, init=None, **options) -> RegistrationResult:
    """Point-to-plane ICP of points (N x 3, mm) to a Surface; options as for ``icp``."""
    options.setdefault("accelerate", None)
    return icp(points, surface, init, model=POINT_TO_PLANE, **options)
