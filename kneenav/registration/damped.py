"""Damped point-to-plane proposals: a Gauss-Newton step shortened instead of dropped.

The ICP loop (:mod:`kneenav.registration.icp`) tries a point-to-plane step once the
closed-form steps have become small, and drops it when it would move the points by more than
``PLANE_MAX_MOVE_MM``. Along a flat valley of the closest-point error (a piece of femoral
shaft slides and turns almost freely) the Gauss-Newton step is long, so it is always dropped
and the loop creeps on with point-to-point steps of ~0.003 mm until its iteration cap.
Here the step is kept in its direction and shortened to :data:`MAX_MOVE_MM` (a damped,
trust-region step); the loop still keeps it only when it lowers the exact RMS, so the RMS
history stays monotone.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..transforms import apply
from .models import RigidModel, _RigidFitter, rigid_plane_pose, rigid_plane_solve

__all__ = ["MAX_MOVE_MM", "shortened", "DampedRigidModel", "DAMPED_RIGID"]

#: the longest proposal (RMS displacement of the points, mm): below the loop's 2 mm limit
MAX_MOVE_MM = 1.5


def shortened(pose: Callable[[float], np.ndarray], T: np.ndarray, P: np.ndarray,
              max_move_mm: float = MAX_MOVE_MM, w: np.ndarray | None = None) -> np.ndarray:
    """``pose(a)`` (the full step at a = 1) for the largest ``a`` in (0, 1] that moves the
    points ``P`` (data coordinates; ``T`` the current pose) by at most ``max_move_mm`` RMS
    (weighted by ``w``, summing to 1, when the points are)."""
    X = apply(T, P)

    def move(a):
        d = apply(pose(a), P) - X
        dd = np.sum(d * d, axis=1)
        return float(np.sqrt(np.mean(dd) if w is None else w @ dd))

    a = 1.0
    for _ in range(4):  # the displacement is nearly linear in a: two rounds suffice
        m = move(a)
        if m <= max_move_mm:
            break
        a *= 0.95 * max_move_mm / m
    return pose(a)


class _DampedRigidFitter(_RigidFitter):
    def plane_step(self, T, P, C, N):
        w = self.w if self.weighted else None
        solved = rigid_plane_solve(apply(T, P), C, N, w)
        if solved is None:
            return None
        return shortened(lambda a: rigid_plane_pose(*solved, a) @ T, T, P, w=w)


class DampedRigidModel(RigidModel):
    """Rigid ICP (Horn steps) whose point-to-plane proposals are shortened, not dropped."""

    name = "rigid-damped"

    def fitter(self, P, T0):
        return _DampedRigidFitter(P, T0)


DAMPED_RIGID = DampedRigidModel()
