"""Iterative closest point: rigid (Horn) and generalised affine (QR least squares).

Each iteration pairs every data point with its exact closest point on the surface,
records the RMS of those distances, and re-solves the transform in closed form against
them. Because the closed-form step can only lower the paired error and re-pairing can
only lower it further, the RMS never increases (Besl & McKay 1992; the affine
generalisation keeps this property).
"""

from __future__ import annotations

import time

import numpy as np

from ..errors import KneenavError
from ..surface import Surface
from ..transforms import apply, as_points, as_transform
from .affine import AffineSolver
from .horn import _horn_unchecked
from .result import RegistrationResult

__all__ = ["rigid_icp", "affine_icp", "register", "DEFAULT_TOLERANCE", "DEFAULT_MAX_ITERATIONS"]

#: stop when the RMS falls by less than this fraction of itself in one iteration
DEFAULT_TOLERANCE = 1e-6
DEFAULT_MAX_ITERATIONS = 200
MODELS = ("rigid", "affine")


def _as_surface(surface) -> Surface:
    s = getattr(surface, "surface", surface)  # an atlas carries its Surface
    if not isinstance(s, Surface):
        raise KneenavError(f"expected a kneenav.Surface to register to, got {type(surface).__name__}")
    return s


def _check_options(max_iterations, tolerance, trim_fraction, max_distance_mm):
    if int(max_iterations) < 1:
        raise KneenavError("max_iterations must be at least 1")
    if not (np.isfinite(tolerance) and tolerance >= 0):
        raise KneenavError("tolerance must be a non-negative relative RMS change")
    if trim_fraction is not None and not (0.1 <= trim_fraction <= 1.0):
        raise KneenavError("trim_fraction must lie in [0.1, 1] (fraction of points kept)")
    if max_distance_mm is not None and not (max_distance_mm > 0):
        raise KneenavError("max_distance_mm must be a positive distance in mm")


def _select(sq: np.ndarray, trim_fraction, max_distance_mm) -> np.ndarray | None:
    """Indices of the correspondences kept this iteration (None: all of them)."""
    if trim_fraction is None and max_distance_mm is None:
        return None
    keep = np.ones(len(sq), dtype=bool)
    if max_distance_mm is not None:
        keep &= sq <= max_distance_mm**2
    if trim_fraction is not None and trim_fraction < 1.0:
        k = max(1, int(np.ceil(trim_fraction * len(sq))))
        order = np.argpartition(sq, k - 1)[:k]
        m = np.zeros(len(sq), dtype=bool)
        m[order] = True
        keep &= m
    return np.flatnonzero(keep)


def _icp(
    points,
    surface,
    init,
    model: str,
    max_iterations: int,
    tolerance: float,
    trim_fraction: float | None,
    max_distance_mm: float | None,
) -> RegistrationResult:
    t0 = time.perf_counter()
    if model not in MODELS:
        raise KneenavError(f"model must be one of {MODELS}, got {model!r}")
    min_count = 3 if model == "rigid" else 4
    P = as_points(points, name="digitized points", min_count=min_count)
    S = _as_surface(surface)
    T0 = np.eye(4) if init is None else as_transform(init, name="initial transform")
    _check_options(max_iterations, tolerance, trim_fraction, max_distance_mm)
    n = len(P)

    X0 = apply(T0, P)  # rigid stage: points in the start pose; T = D @ T0
    w_all = np.full(n, 1.0 / n)
    solver = AffineSolver(P) if model == "affine" else None
    T = T0
    history: list[float] = []
    converged = False
    used = n
    for k in range(int(max_iterations) + 1):
        sq, _, C = S.closest_raw(np.ascontiguousarray(apply(T, P)))
        sel = _select(sq, trim_fraction, max_distance_mm)
        used = n if sel is None else len(sel)
        if used < min_count:
            raise KneenavError(
                f"only {used} of {n} points found a surface correspondence within the "
                f"rejection limits (need {min_count}); the start pose is too far off or "
                "max_distance_mm / trim_fraction are too strict"
            )
        rms = float(np.sqrt(np.mean(sq if sel is None else sq[sel])))
        history.append(rms)
        if k > 0 and (history[-2] - rms <= tolerance * history[-2] or rms == 0.0):
            converged = True
            break
        if k == int(max_iterations):
            break
        if model == "rigid":
            if sel is None:
                D = _horn_unchecked(X0, C, w_all)
            else:
                D = _horn_unchecked(X0[sel], C[sel], np.full(used, 1.0 / used))
            T = D @ T0
        else:
            T = solver.solve(C) if sel is None else AffineSolver(P[sel]).solve(C[sel])

    d_all = np.sqrt(np.maximum(sq, 0.0))
    return RegistrationResult(
        transform=T,
        rms=history[-1],
        iterations=len(history) - 1,
        converged=converged,
        rms_history=tuple(history),
        model=model,
        n_points=n,
        n_correspondences=used,
        p95_distance_mm=float(np.percentile(d_all, 95)),
        max_distance_mm=float(d_all.max()),
        time_s=time.perf_counter() - t0,
    )


def rigid_icp(
    points,
    surface,
    init=None,
    *,
    max_iterations: int = DEFAULT_MAX_ITERATIONS,
    tolerance: float = DEFAULT_TOLERANCE,
    trim_fraction: float | None = None,
    max_distance_mm: float | None = None,
) -> RegistrationResult:
    """Rigid ICP of digitized points (N x 3, mm) to a surface, each step solved by Horn.

    ``init`` (4 x 4, points -> surface) is the start pose; the result is
    ``rigid update @ init``, a proper rotation whenever ``init`` is rigid. Stops when the
    RMS drops by less than ``tolerance`` (relative) in one iteration or after
    ``max_iterations``. ``trim_fraction`` (keep that fraction of closest pairs) and
    ``max_distance_mm`` reject outliers for partial or noisy digitization; both are off
    by default, reproducing the published method exactly.
    """
    return _icp(points, surface, init, "rigid", max_iterations, tolerance, trim_fraction,
                max_distance_mm)


def affine_icp(
    points,
    surface,
    init=None,
    *,
    max_iterations: int = DEFAULT_MAX_ITERATIONS,
    tolerance: float = DEFAULT_TOLERANCE,
    trim_fraction: float | None = None,
    max_distance_mm: float | None = None,
) -> RegistrationResult:
    """Generalised affine ICP: each step is the 12-parameter least-squares affine (QR).

    The QR factorisation of the design matrix is computed once per call, since the data
    points do not change between iterations. Options as for :func:`rigid_icp`.
    """
    return _icp(points, surface, init, "affine", max_iterations, tolerance, trim_fraction,
                max_distance_mm)


def register(
    points,
    surface,
    init=None,
    model: str = "affine",
    **options,
) -> RegistrationResult:
    """The method's registration: rigid ICP, then (``model="affine"``) affine ICP from it.

    Returns the last stage's result; for the affine model its ``rigid_stage`` holds the
    rigid result. ``options`` are passed to both stages (see :func:`rigid_icp`).
    """
    if model not in MODELS:
        raise KneenavError(f"model must be 'rigid' or 'affine', got {model!r}")
    t0 = time.perf_counter()
    rigid = rigid_icp(points, surface, init, **options)
    if model == "rigid":
        return rigid
    aff = affine_icp(points, surface, rigid.transform, **options)
    from dataclasses import replace

    return replace(aff, rigid_stage=rigid, time_s=time.perf_counter() - t0)
