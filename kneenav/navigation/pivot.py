"""Kinematic hip centre by pivot calibration of tracked femur-marker poses.

While the surgeon circumducts the leg, the femoral head turns about a point that is fixed
both in the camera (the pelvis is held still) and in the femur reference marker. For poses
``(R_i, t_i)`` (marker -> camera) the least-squares pivot solves the stacked system

    [R_i  -I] [p_marker; p_camera] = -t_i

with ``scipy.linalg.lstsq``. ``p_marker`` is the hip centre in the femur reference frame,
the frame a :class:`~kneenav.navigation.NavigationSession` works in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import lstsq
from scipy.spatial.transform import Rotation

from ..errors import KneenavError

__all__ = [
    "PivotResult",
    "pivot_calibration",
    "MIN_PIVOT_POSES",
    "MIN_PIVOT_RANGE_DEG",
    "MAX_PIVOT_CONDITION",
]

#: fewest poses accepted (a circumduction at 20-60 Hz gives hundreds)
MIN_PIVOT_POSES = 10
#: the largest rotation between any pose and the first must reach this (deg)
MIN_PIVOT_RANGE_DEG = 15.0
#: condition number of the stacked system above which the pivot is called undetermined
#: (a 20-30 deg circumduction gives 8-12; rotation about a single axis leaves the pivot free
#: along that axis: infinite condition)
MAX_PIVOT_CONDITION = 100.0
#: a rigid pose's bottom row is [0, 0, 0, 1] to within this (a transposed, column-major pose
#: carries its translation there)
BOTTOM_ROW_TOL = 1e-6
#: largest |R^T R - I| entry and |det R - 1| of a pose's rotation block (tracker rotations
#: are orthonormal to float precision; a scaled or mirrored block is not a marker pose)
ROTATION_TOL = 1e-3


@dataclass(frozen=True, eq=False)
class PivotResult:
    """A kinematic hip centre (mm)."""

    hip_center: np.ndarray  #: in the femur reference-marker frame
    hip_center_camera: np.ndarray  #: the fixed pivot in the camera (tracker) frame
    rms_mm: float  #: RMS distance of the per-pose pivot positions from the fitted one
    max_residual_mm: float
    n_poses: int
    angular_range_deg: float  #: largest rotation of any pose relative to the first
    condition_number: float  #: of the stacked 3n x 6 system

    def to_dict(self) -> dict:
        return {
            "hip_center": self.hip_center.tolist(),
            "hip_center_camera": self.hip_center_camera.tolist(),
            "rms_mm": self.rms_mm,
            "max_residual_mm": self.max_residual_mm,
            "n_poses": self.n_poses,
            "angular_range_deg": self.angular_range_deg,
            "condition_number": self.condition_number,
        }

    @classmethod
    def from_dict(cls, d: dict) -> PivotResult:
        try:
            return cls(
                hip_center=np.asarray(d["hip_center"], dtype=float),
                hip_center_camera=np.asarray(d["hip_center_camera"], dtype=float),
                rms_mm=float(d["rms_mm"]),
                max_residual_mm=float(d["max_residual_mm"]),
                n_poses=int(d["n_poses"]),
                angular_range_deg=float(d["angular_range_deg"]),
                condition_number=float(d["condition_number"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise KneenavError(f"not a kneenav pivot record: {exc!r}") from None


def as_poses(poses, *, name: str = "femur poses") -> np.ndarray:
    """Validate n x 4 x 4 rigid marker -> camera poses (mm)."""
    try:
        P = np.asarray(poses, dtype=float)
    except (TypeError, ValueError) as exc:
        raise KneenavError(f"{name} must be numeric 4 x 4 matrices ({exc})") from None
    if P.ndim == 2 and P.shape == (4, 4):
        P = P[None]
    if P.ndim != 3 or P.shape[1:] != (4, 4):
        raise KneenavError(f"{name} must have shape (n, 4, 4); got {P.shape}")
    bad = ~np.isfinite(P).all(axis=(1, 2))
    if bad.any():
        raise KneenavError(
            f"{name}: {int(bad.sum())} pose(s) contain NaN or inf (first {np.flatnonzero(bad)[:5]}"
            "); the marker was probably not visible: drop those frames"
        )
    bottom = np.abs(P[:, 3] - [0.0, 0.0, 0.0, 1.0]).max(axis=1)
    bad = bottom > BOTTOM_ROW_TOL
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise KneenavError(
            f"{name}: pose {i} has bottom row {np.round(P[i, 3], 4).tolist()}, not [0, 0, 0, 1] "
            f"({int(bad.sum())} such pose(s)); is the file column-major / transposed? "
            "write each 4 x 4 row by row, translation in the last column"
        )
    R = P[:, :3, :3]
    err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    bad = (err > ROTATION_TOL) | (np.abs(np.linalg.det(R) - 1.0) > ROTATION_TOL)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise KneenavError(
            f"{name}: {int(bad.sum())} pose(s) are not rigid (rotation part not orthonormal "
            f"with det +1, first pose {i}, indices {np.flatnonzero(bad)[:5].tolist()}); send "
            "tracker marker poses unscaled, row by row (is the file column-major / transposed?)"
        )
    return P


def angular_range_deg(P: np.ndarray) -> float:
    """Largest rotation (deg) of any pose relative to the first."""
    R = P[:, :3, :3]
    return float(np.degrees(Rotation.from_matrix(np.einsum("nij,kj->nik", R, R[0]))
                            .magnitude().max()))


def pivot_lstsq(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, float]:
    """The least-squares pivot of validated poses ``P`` (n x 4 x 4): the point fixed in
    the marker frame, the point fixed in the camera frame, the rank and the condition
    number of the stacked 3n x 6 system."""
    n = len(P)
    R, t = P[:, :3, :3], P[:, :3, 3]
    A = np.zeros((3 * n, 6))
    A[:, :3] = R.reshape(3 * n, 3)
    A[:, 3:] = np.tile(-np.eye(3), (n, 1))
    # Centre the camera-side unknown for conditioning: p_camera = c + q with c = mean t.
    c = t.mean(axis=0)
    sol, _, rank, sv = lstsq(A, -t.reshape(3 * n) + np.tile(c, n))
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    return sol[:3], sol[3:] + c, int(rank), cond


def pivot_calibration(
    poses,
    *,
    min_poses: int = MIN_PIVOT_POSES,
    min_range_deg: float = MIN_PIVOT_RANGE_DEG,
    max_condition: float = MAX_PIVOT_CONDITION,
) -> PivotResult:
    """Least-squares pivot point of tracked femur-marker poses (marker -> camera, mm).

    Raises KneenavError when there are too few poses, the leg was turned through less
    than ``min_range_deg`` or the motion leaves the pivot undetermined (condition number
    above ``max_condition``, e.g. flexion about one axis only): circumduct the leg more.
    """
    P = as_poses(poses)
    n = len(P)
    if n < min_poses:
        raise KneenavError(
            f"pivoting needs at least {min_poses} femur poses, got {n}; record the leg "
            "while circumducting it for a few seconds"
        )
    R = P[:, :3, :3]
    t = P[:, :3, 3]
    angular_range = angular_range_deg(P)
    if angular_range < min_range_deg:
        raise KneenavError(
            f"the femur turned only {angular_range:.1f} deg during pivoting (need at least "
            f"{min_range_deg:.0f} deg): circumduct the leg through a wider cone"
        )
    p_marker, p_camera, rank, cond = pivot_lstsq(P)
    if rank < 6 or cond > max_condition:
        raise KneenavError(
            f"the pivoting motion does not determine the hip centre (condition number "
            f"{cond:.3g} > {max_condition:.0f}): the femur turned about a single axis. "
            "Circumduct the leg (flex, abduct, extend, adduct) rather than only flexing it"
        )
    res = np.einsum("nij,j->ni", R, p_marker) + t - p_camera
    d = np.linalg.norm(res, axis=1)
    return PivotResult(
        hip_center=p_marker,
        hip_center_camera=p_camera,
        rms_mm=float(np.sqrt(np.mean(d**2))),
        max_residual_mm=float(d.max()),
        n_poses=n,
        angular_range_deg=angular_range,
        condition_number=cond,
    )


def tilt_spread_deg(P: np.ndarray) -> np.ndarray:
    """RMS spread (deg) of the poses' rotations about their three principal axes, largest
    first: the singular values / sqrt(n) of the rotation vectors relative to the mean
    rotation, centred. A cone of tilts spreads about two axes; a tilt about one axis leaves
    the second value near zero (and the pivot undetermined along that axis)."""
    rot = Rotation.from_matrix(P[:, :3, :3])
    rv = (rot * rot.mean().inv()).as_rotvec()
    sv = np.linalg.svd(rv - rv.mean(axis=0), compute_uv=False)
    return np.degrees(sv / np.sqrt(len(P)))
