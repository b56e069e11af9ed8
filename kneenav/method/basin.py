"""The basin check: is the rigid stage's minimum the best one nearby?

Rigid ICP from the method's start converges, on these regions, to one of two minima: the
right one, or one rotated ~32-37 deg about the **transepicondylar axis** with an RMS of
~4 mm against ~1 mm (2,800 perturbed trials on 2 real and 12 synthetic femurs: all 40 false
minima sampled from the 396 that bare ICP reached were that rotation, about +x of the atlas
frame, 0.91-1.0 of the axis along x). Such a registration used to return
``converged=True``. The check restarts rigid ICP, on a subsample of the points, from the
converged pose turned by +-``angle_deg`` about the chosen atlas axes through the knee
centre; a restart that reaches a clearly lower RMS is refined on all points, and the lower
of the two full minima wins. The outcome (every restart's RMS and which one won) is
reported in :class:`BasinCheck`.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass

import numpy as np

from ..anatomy.landmarks import FemurLandmarks
from ..errors import KneenavError
from ..registration import RegistrationResult, rigid_icp
from ..surface import Surface
from ..transforms import apply, rotation_about_axis

__all__ = ["BasinSearch", "BasinCheck", "check_basin", "DEFAULT_BASIN_SEARCH"]

_AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class BasinSearch:
    """Where the restarts go: rotations by +-``angle_deg`` about atlas-frame ``axes``
    (``x`` transepicondylar / ML, ``y`` AP, ``z`` the mechanical axis) through the atlas
    knee centre, each run on ``n_points`` points with ``max_iterations``."""

    axes: tuple[str, ...] = ("x",)
    angle_deg: float = 35.0
    n_points: int = 200
    max_iterations: int = 15
    tolerance: float = 1e-3
    #: a restart must lower the subsample RMS by this fraction (and 0.05 mm) to count
    min_gain: float = 0.05

    def __post_init__(self):
        if isinstance(self.axes, str):
            raise KneenavError(f"basin-search axes must be a tuple such as ('x',), got "
                               f"{self.axes!r}")
        bad = [a for a in self.axes if a not in _AXES]
        if bad:
            raise KneenavError(f"basin-search axes must be among x, y, z, got {bad}")
        for name, lo, hi, whole in (("angle_deg", 0.0, 180.0, False), ("n_points", 3, 1e9, True),
                                    ("max_iterations", 1, 1e6, True),
                                    ("tolerance", 0.0, 1.0, False), ("min_gain", 0.0, 1.0, False)):
            v = getattr(self, name)
            if (isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating))
                    or not np.isfinite(v) or not lo <= v <= hi or (whole and v != int(v))):
                raise KneenavError(f"BasinSearch {name} must be a number in [{lo:g}, {hi:g}]"
                                   f"{' (whole)' if whole else ''}, got {v!r}")

    def to_dict(self) -> dict:
        return {"axes": list(self.axes), "angle_deg": self.angle_deg,
                "n_points": self.n_points, "max_iterations": self.max_iterations,
                "tolerance": self.tolerance, "min_gain": self.min_gain}


DEFAULT_BASIN_SEARCH = BasinSearch()


@dataclass(frozen=True)
class BasinCheck:
    """What the basin check found (RMS in mm on the subsample unless said otherwise)."""

    restarts: tuple[str, ...]  #: e.g. "x+35"
    restart_rms_mm: tuple[float, ...]
    primary_rms_mm: float  #: the primary pose's RMS on the subsample
    switched: bool  #: a restart's minimum replaced the primary one
    best: str  #: "primary" or the winning restart
    full_rms_mm: float  #: the chosen rigid minimum's RMS on all points
    time_s: float = 0.0  #: wall time of the whole check

    def to_dict(self) -> dict:
        return {"restarts": list(self.restarts), "restart_rms_mm": list(self.restart_rms_mm),
                "primary_rms_mm": self.primary_rms_mm, "switched": self.switched,
                "best": self.best, "full_rms_mm": self.full_rms_mm, "time_s": self.time_s}


def _subsample(P: np.ndarray, n: int) -> np.ndarray:
    """A deterministic, evenly spread subsample (every k-th point)."""
    if len(P) <= n:
        return P
    idx = np.linspace(0, len(P) - 1, n).round().astype(int)
    return P[idx]


def _distances(surface, X: np.ndarray) -> np.ndarray:
    """Exact distances of X to the surface (a kneenav Surface or anything with closest())."""
    f = getattr(surface, "distances", None)
    return f(X) if f is not None else surface.closest(X).distances


def _restart(Q: np.ndarray, surface: Surface, T: np.ndarray, options: dict
             ) -> RegistrationResult | None:
    """One restart from pose T, or None when it finds no correspondences.

    Restarts are only compared (their RMS) and, if one wins, refined on all points: the
    closest-point kernel's choice of a tied triangle serves them as well as libigl's, ~1 ms
    cheaper per query (see :mod:`kneenav.closest`)."""
    ties = getattr(surface, "kernel_ties", None)
    with ties() if ties is not None else contextlib.nullcontext():
        try:
            return rigid_icp(Q, surface, T, **options)
        except KneenavError:
            return None


def check_basin(
    points: np.ndarray,
    surface: Surface,
    rigid: RegistrationResult,
    atlas_landmarks: FemurLandmarks,
    search: BasinSearch = DEFAULT_BASIN_SEARCH,
    *,
    pool=None,
    **options,
) -> tuple[RegistrationResult, BasinCheck]:
    """Restart rigid ICP around ``rigid`` (see module doc); returns the better rigid
    result (on all points, its ``init`` the primary's) and the report. ``pool``: an
    executor (threads) to run the restarts side by side; the outcome is the same."""
    t0 = time.perf_counter()
    F = atlas_landmarks.frame()
    c = atlas_landmarks.knee_center
    Q = _subsample(np.asarray(points, float), search.n_points)
    sub_opts = dict(options, max_iterations=search.max_iterations, tolerance=search.tolerance)
    d0 = _distances(surface, apply(rigid.transform, Q))
    primary = float(np.sqrt(np.mean(d0**2)))
    names, rms, poses = [], [], []
    starts = []
    for a in search.axes:
        for sign in (1, -1):
            R = rotation_about_axis(F[:3, _AXES[a]], sign * search.angle_deg, c)
            starts.append((f"{a}{'+' if sign > 0 else '-'}{search.angle_deg:g}",
                           R @ rigid.transform))
    if pool is not None and len(starts) > 1:
        # every restart but the last in the pool, the last here, side by side: same results
        ahead = [pool.submit(_restart, Q, surface, T, sub_opts) for _, T in starts[:-1]]
        last = _restart(Q, surface, starts[-1][1], sub_opts)
        done = [f.result() for f in ahead] + [last]
    else:
        done = [_restart(Q, surface, T, sub_opts) for _, T in starts]
    for (name, _), r in zip(starts, done, strict=True):
        if r is None:
            continue  # a restart that finds nothing is no better basin
        names.append(name)
        rms.append(float(r.rms))
        poses.append(r.transform)
    best, chosen = "primary", rigid
    if rms:
        k = int(np.argmin(rms))
        if rms[k] < primary * (1 - search.min_gain) - 0.05:
            # refine on all points from the restart's minimum; keep the lower full minimum
            try:
                full = rigid_icp(points, surface, poses[k], **options)
            except KneenavError:
                full = None
            if full is not None and full.rms < rigid.rms:
                from dataclasses import replace

                best = names[k]
                # the refined minimum is a rigid update of the method's start pose
                chosen = replace(full, init=rigid.init)
    report = BasinCheck(tuple(names), tuple(rms), primary, best != "primary", best,
                        float(chosen.rms), time.perf_counter() - t0)
    return chosen, report
