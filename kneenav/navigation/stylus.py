"""Stylus tip calibration by pivoting: the tip rests in a divot while the stylus is turned.

The tip is a point fixed in the stylus marker's frame (the *tip offset*) and, while it
pivots, fixed in the tracker (or reference) frame too (the *pivot point*): the same
least-squares pivot as the kinematic hip centre (:func:`kneenav.navigation.pivot.pivot_lstsq`,
``[R_i -I][offset; pivot] = -t_i``). ``method="sphere"`` instead fits a sphere to the
marker origins ``t_i`` (its centre is the pivot point, as scikit-surgery's sphere fitting
does) and averages the offset ``R_i^T (pivot - t_i)``. Poses are stylus marker -> tracker
(or -> reference, e.g. PLUS's ``StylusToReference``), 4 x 4, mm. After calibration the tip
of a pose ``T`` is ``T @ [offset, 1]`` (:meth:`StylusCalibration.tip`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from ..errors import KneenavError
from ..io import read_json, read_text
from .pivot import (
    MAX_PIVOT_CONDITION,
    MIN_PIVOT_POSES,
    MIN_PIVOT_RANGE_DEG,
    angular_range_deg,
    as_poses,
    pivot_lstsq,
    tilt_spread_deg,
)

__all__ = ["StylusCalibration", "calibrate_stylus", "read_poses", "METHODS",
           "MIN_TIP_LENGTH_MM", "MAX_TIP_LENGTH_MM", "MIN_TILT_SPREAD_DEG"]

METHODS = ("pivot", "sphere")
#: plausible marker-origin-to-tip distance of a tracked surgical stylus (mm): NDI / Atracsys
#: pointers are ~100-250 mm; below 20 mm the poses are usually in metres, above 500 mm
#: usually inverted (tracker -> marker, which swaps tip and pivot: ~ the camera distance)
MIN_TIP_LENGTH_MM, MAX_TIP_LENGTH_MM = 20.0, 500.0
#: least RMS tilt (deg) about the weaker principal axis (:func:`tilt_spread_deg`): a ring of
#: 7.5 deg tilts (the least accepted 15 deg range) spreads 5.3 deg about both axes; +-30 deg
#: about one axis with +-3 deg of spin spreads only 2.1 deg and biased the tip by 0.6 mm
MIN_TILT_SPREAD_DEG = 4.0


@dataclass(frozen=True, eq=False)
class StylusCalibration:
    """A calibrated stylus tip (mm)."""

    tip_offset: np.ndarray  #: the tip in the stylus marker's frame
    pivot_point: np.ndarray  #: the pivot (divot) in the tracker / reference frame
    rms_mm: float  #: RMS distance of the per-pose tip positions from the pivot point
    max_residual_mm: float
    n_poses: int
    angular_range_deg: float  #: largest rotation of any pose relative to the first
    condition_number: float  #: of the least-squares system (pivot or sphere)
    method: str = "pivot"

    @property
    def tip_length_mm(self) -> float:
        """Distance of the tip from the marker origin."""
        return float(np.linalg.norm(self.tip_offset))

    def tip(self, poses) -> np.ndarray:
        """Tip positions (n x 3, or 3 for one pose) of stylus marker poses, in their frame."""
        P = as_poses(poses, name="stylus poses")
        out = np.einsum("nij,j->ni", P[:, :3, :3], self.tip_offset) + P[:, :3, 3]
        return out[0] if np.ndim(poses) == 2 else out

    def summary(self) -> str:
        off, piv = (", ".join(f"{v:.2f}" for v in a) for a in (self.tip_offset, self.pivot_point))
        return (f"tip offset [{off}] mm in the marker frame (length {self.tip_length_mm:.1f} "
                f"mm), pivot [{piv}], RMS {self.rms_mm:.2f} mm from {self.n_poses} poses, "
                f"range {self.angular_range_deg:.0f} deg ({self.method})")

    def to_dict(self) -> dict:
        return {"tip_offset": self.tip_offset.tolist(), "pivot_point": self.pivot_point.tolist(),
                "rms_mm": self.rms_mm, "max_residual_mm": self.max_residual_mm,
                "n_poses": self.n_poses, "angular_range_deg": self.angular_range_deg,
                "condition_number": self.condition_number, "method": self.method}


def _sphere(t: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares sphere centre through points ``t`` (algebraic start, then geometric)."""
    c = t.mean(axis=0)
    scale = float(np.sqrt(((t - c) ** 2).sum(1).mean())) or 1.0
    u = (t - c) / scale  # centred and scaled: the condition number does not depend on mm
    A = np.column_stack([2 * u, np.ones(len(u))])
    sol, *_ = np.linalg.lstsq(A, (u * u).sum(1), rcond=None)
    sv = np.linalg.svd(A, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    centre = c + scale * sol[:3]
    fit = least_squares(lambda x: np.linalg.norm(t - x, axis=1)
                        - np.linalg.norm(t - x, axis=1).mean(), centre)
    return fit.x, cond


def _check_tip_length(length: float, t: np.ndarray) -> None:
    """KneenavError for a tip length no tracked stylus has, naming the likely cause."""
    if MIN_TIP_LENGTH_MM <= length <= MAX_TIP_LENGTH_MM:
        return
    span = float(np.ptp(t, axis=0).max())
    if length < MIN_TIP_LENGTH_MM:
        cause = ("the poses look like metres (the marker moved only "
                 f"{span:.3g} units): send millimetres" if span < 1.0 else
                 "are the poses in metres, or was the tip not held in the divot?")
    else:
        cause = ("are the poses inverted (tracker -> marker instead of marker -> tracker)? "
                 "invert them, or check the tip stayed in the divot")
    raise KneenavError(
        f"calibrated stylus tip length {length:.3g} mm is outside the plausible "
        f"{MIN_TIP_LENGTH_MM:.0f}-{MAX_TIP_LENGTH_MM:.0f} mm: {cause}")


def calibrate_stylus(
    poses,
    method: str = "pivot",
    *,
    min_poses: int = MIN_PIVOT_POSES,
    min_range_deg: float = MIN_PIVOT_RANGE_DEG,
    max_condition: float = MAX_PIVOT_CONDITION,
) -> StylusCalibration:
    """Tip offset and pivot point from stylus marker poses (n x 4 x 4, mm) recorded while
    the tip pivots in a divot. KneenavError when there are too few poses, the stylus
    turned through less than ``min_range_deg`` or about one axis only (undetermined), and
    when the tip length is outside ``MIN_TIP_LENGTH_MM``-``MAX_TIP_LENGTH_MM`` (metres or
    inverted poses)."""
    if method not in METHODS:
        raise KneenavError(f"stylus calibration method must be one of {METHODS}, got {method!r}")
    P = as_poses(poses, name="stylus poses")
    n = len(P)
    if n < min_poses:
        raise KneenavError(f"stylus calibration needs at least {min_poses} poses, got {n}; "
                           "record the stylus for a few seconds while pivoting it")
    rng = angular_range_deg(P)
    if rng < min_range_deg:
        raise KneenavError(
            f"the stylus turned only {rng:.1f} deg while pivoting (need at least "
            f"{min_range_deg:.0f} deg): keep the tip in the divot and tilt the stylus "
            "through a wider cone")
    spread = tilt_spread_deg(P)
    if spread[1] < MIN_TILT_SPREAD_DEG:
        raise KneenavError(
            f"the stylus turned about a single axis ({spread[0]:.1f} deg RMS about one axis, "
            f"only {spread[1]:.1f} deg about any other; need {MIN_TILT_SPREAD_DEG:.0f}): the "
            "tip is undetermined along that axis; tilt it in every direction (a cone) with the "
            "tip in the divot")
    R, t = P[:, :3, :3], P[:, :3, 3]
    if method == "pivot":
        offset, pivot, rank, cond = pivot_lstsq(P)
    else:
        pivot, cond = _sphere(t)
        rank = 6
        offset = np.einsum("nji,nj->ni", R, pivot - t).mean(axis=0)
    if rank < 6 or cond > max_condition:
        raise KneenavError(
            f"the stylus motion does not determine the tip (condition number {cond:.3g} > "
            f"{max_condition:.0f}): it turned about a single axis; tilt it in every "
            "direction (a cone) with the tip in the divot")
    _check_tip_length(float(np.linalg.norm(offset)), t)
    d = np.linalg.norm(np.einsum("nij,j->ni", R, offset) + t - pivot, axis=1)
    return StylusCalibration(offset, pivot, float(np.sqrt(np.mean(d**2))), float(d.max()), n,
                             rng, cond, method)


def read_poses(path) -> np.ndarray:
    """Stylus poses from a file: JSON (a list of 4 x 4, or ``{"poses": [...]}``) or text
    with one pose per line, 16 numbers (the 4 x 4 row by row) or 12 (its top 3 rows)."""
    name = str(path).lower()
    if name.endswith(".json"):
        obj = read_json(path)
        if isinstance(obj, dict):
            obj = obj.get("poses")
        if not isinstance(obj, list):
            raise KneenavError(f"{path}: expected a list of 4 x 4 poses or {{'poses': [...]}}")
        return as_poses(obj, name=f"poses in {path}")
    rows = []
    for i, line in enumerate(read_text(path, "poses file").splitlines(), 1):
        s = line.split("#")[0].replace(",", " ").replace(";", " ").split()
        if not s:
            continue
        try:
            v = [float(x) for x in s]
        except ValueError:
            if not rows:
                continue  # a header line
            raise KneenavError(f"{path}:{i}: not a number in {line[:80]!r}") from None
        if len(v) not in (12, 16):
            raise KneenavError(f"{path}:{i}: a pose is 16 numbers (4 x 4 row by row) or 12 "
                               f"(the top 3 rows), got {len(v)}")
        rows.append(np.vstack([np.reshape(v, (-1, 4)), [0, 0, 0, 1]])[:4])
    if not rows:
        raise KneenavError(f"{path} holds no poses")
    return as_poses(np.array(rows), name=f"poses in {path}")
