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
from scipy.linalg import cho_factor, cho_solve
from scipy.spatial.transform import Rotation

from ..errors import KneenavError
from ..surface import MIN_EXTENT_MM, Surface
from ..transforms import apply, as_points, as_transform, invert, linear_singular_values
from .affine import AffineSolver
from .horn import _horn_unchecked, check_not_collinear
from .result import RegistrationResult

__all__ = ["rigid_icp", "affine_icp", "register", "DEFAULT_TOLERANCE", "DEFAULT_MAX_ITERATIONS"]

#: stop when the RMS falls by less than this fraction of itself in one iteration
DEFAULT_TOLERANCE = 1e-5
DEFAULT_MAX_ITERATIONS = 200
#: ... or by less than this many mm (exact, noise-free data converge towards RMS 0)
ABS_TOLERANCE_MM = 1e-9
MODELS = ("rigid", "affine")


def _as_surface(surface) -> Surface:
    s = getattr(surface, "surface", surface)  # an atlas carries its Surface
    if not isinstance(s, Surface):
        raise KneenavError(
            f"expected a kneenav.Surface to register to, got {type(surface).__name__}"
        )
    return s


#: an affine stage that stretches the points beyond this range (singular values of its own
#: step) has not found an anatomical fit: it is refused rather than reported with a tiny RMS
AFFINE_SCALE_RANGE = (0.5, 2.0)
#: points spanning more than this multiple of the surface are in the wrong units
MAX_EXTENT_RATIO = 20.0


def _check_units(P: np.ndarray, S: Surface) -> None:
    """Refuse points whose size says they are not in millimetres."""
    extent = float(np.ptp(P, axis=0).max())
    if extent < MIN_EXTENT_MM:
        raise KneenavError(
            f"the digitized points span only {extent:.4g} units; kneenav works in millimetres "
            "and this looks like metres: multiply the points by 1000"
        )
    if extent > MAX_EXTENT_RATIO * S.extent_mm:
        raise KneenavError(
            f"the digitized points span {extent:.4g} units but the surface only "
            f"{S.extent_mm:.4g} mm: points and surface are in different units"
        )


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


class _Accelerator:
    """Besl & McKay's accelerated ICP (IEEE PAMI 14:239, 1992, section IV-C).

    The registration state is the position of four reference points (the data centroid
    and one RMS-radius step along each axis) under the current transform: 12 numbers in
    mm that fix an affine transform and, projected by Horn, a rigid one. When the last
    two state steps point the same way (within 10 deg), the state is extrapolated along
    them to where a line or parabola through the last three RMS values predicts the
    minimum. The loop evaluates the extrapolated pose and keeps it only if its RMS is
    lower than the current one, so the RMS stays monotone.
    """

    MAX_ANGLE_DEG = 10.0
    MAX_STEP = 25.0

    def __init__(self, P: np.ndarray, model: str, T0: np.ndarray) -> None:
        self.ref = _reference_points(P)
        self.ref0 = apply(T0, self.ref)  # rigid guesses are D @ T0, like the Horn steps
        self.T0 = T0
        self.model = model
        self.reset()

    def reset(self) -> None:
        self.q: list[np.ndarray] = []
        self.d: list[float] = []

    def _state(self, T: np.ndarray) -> np.ndarray:
        return apply(T, self.ref).ravel()

    def _transform(self, q: np.ndarray) -> np.ndarray:
        Q = q.reshape(4, 3)
        if self.model == "rigid":
            return _horn_unchecked(self.ref0, Q, np.full(4, 0.25)) @ self.T0
        A = (Q[1:] - Q[0]).T / np.linalg.norm(self.ref[1] - self.ref[0])
        T = np.eye(4)
        T[:3, :3] = A
        T[:3, 3] = Q[0] - A @ self.ref[0]
        return T

    def propose(self, T: np.ndarray, d: float) -> np.ndarray | None:
        self.q.append(self._state(T))
        self.d.append(d)
        if len(self.q) < 3:
            return None
        self.q, self.d = self.q[-3:], self.d[-3:]
        dq1 = self.q[2] - self.q[1]
        dq0 = self.q[1] - self.q[0]
        n1, n0 = np.linalg.norm(dq1), np.linalg.norm(dq0)
        if n1 < 1e-12 or n0 < 1e-12:
            return None
        if np.dot(dq1, dq0) / (n1 * n0) < np.cos(np.radians(self.MAX_ANGLE_DEG)):
            return None
        v = np.array([-(n1 + n0), -n1, 0.0])
        dd = np.array(self.d)
        a1, b1 = np.polyfit(v, dd, 1)
        a2, b2, _ = np.polyfit(v, dd, 2)
        vmax = self.MAX_STEP * n1
        v1 = -b1 / a1 if a1 < 0 else np.inf
        v2 = -b2 / (2 * a2) if a2 > 0 else np.inf
        if 0 < v2 < v1 < vmax:
            step = v2
        elif 0 < v1 < vmax:
            step = v1
        else:
            step = vmax
        return self._transform(self.q[2] + step * dq1 / n1)


ACCELERATIONS = ("plane", "besl-mckay", None)


def _accel_mode(accelerate) -> str | None:
    if accelerate is True:
        return "plane"
    if accelerate is False or accelerate is None:
        return None
    if accelerate not in ACCELERATIONS:
        raise KneenavError(f"accelerate must be one of {ACCELERATIONS}, got {accelerate!r}")
    return accelerate


#: point-to-plane trials start once a closed-form step moves the points less than this
#: (RMS, mm): far from the optimum the method's own steps choose the basin
PLANE_SWITCH_MM = 2.0


def _reference_points(P: np.ndarray) -> np.ndarray:
    """Centroid and one RMS radius along each axis: four points that track a transform."""
    c = P.mean(axis=0)
    L = float(np.sqrt(np.mean(np.sum((P - c) ** 2, axis=1)))) or 1.0
    return np.vstack([c, c + L * np.eye(3)])


def _step_mm(T_a: np.ndarray, T_b: np.ndarray, ref: np.ndarray) -> float:
    """RMS displacement (mm) of the reference points between two poses."""
    d = apply(T_a, ref) - apply(T_b, ref)
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def _normal_solve(J: np.ndarray, r: np.ndarray) -> np.ndarray | None:
    """Least squares by Cholesky of the small normal matrix (a proposal needs no more)."""
    JtJ = J.T @ J
    JtJ[np.diag_indices_from(JtJ)] += 1e-12 * np.trace(JtJ)
    try:
        L = cho_factor(JtJ)
    except np.linalg.LinAlgError:
        return None
    return cho_solve(L, J.T @ r)


def _plane_step(T, P, C, N, model: str) -> np.ndarray | None:
    """A trial pose from the point-to-plane (Chen & Medioni) solution of the same pairs.

    Near the minimum the closest-point distance behaves like the distance to the tangent
    plane, so this step converges in a handful of iterations where the point-to-point
    step slides slowly along the bone. It is only a proposal: the loop keeps it only if
    its exact closest-point RMS is lower than the current one.
    """
    X = apply(T, P)
    if model == "rigid":
        c0 = X.mean(axis=0)
        J = np.hstack([np.cross(X - c0, N), N])
        r = np.einsum("ij,ij->i", C - X, N)
        sol = _normal_solve(J, r)
        if sol is None:
            return None
        R = Rotation.from_rotvec(sol[:3]).as_matrix()
        D = np.eye(4)
        D[:3, :3] = R
        D[:3, 3] = c0 + sol[3:] - R @ c0
        return D @ T
    c0 = P.mean(axis=0)
    Q = np.hstack([P - c0, np.ones((len(P), 1))])
    J = (N[:, :, None] * Q[:, None, :]).reshape(len(P), 12)
    sol = _normal_solve(J, np.einsum("ij,ij->i", C, N))
    if sol is None:
        return None
    M = sol.reshape(3, 4)
    out = np.eye(4)
    out[:3, :3] = M[:, :3]
    out[:3, 3] = M[:, 3] - M[:, :3] @ c0
    # a trial may not flip handedness (a mirrored contralateral start stays mirrored)
    if not np.isfinite(out).all() or np.linalg.det(out[:3, :3]) * np.linalg.det(T[:3, :3]) <= 0:
        return None
    return out


def _icp(
    points,
    surface,
    init,
    model: str,
    max_iterations: int,
    tolerance: float,
    trim_fraction: float | None,
    max_distance_mm: float | None,
    accelerate: str | bool | None = "plane",
    start_query: tuple | None = None,
) -> tuple[RegistrationResult, tuple]:
    """The ICP loop; also returns the last closest-point query (valid at the result).

    ``start_query`` is a closest-point query already made at ``init`` (register() hands
    the rigid stage's last one to the affine stage instead of repeating it).
    """
    t0 = time.perf_counter()
    if model not in MODELS:
        raise KneenavError(f"model must be one of {MODELS}, got {model!r}")
    min_count = 3 if model == "rigid" else 4
    P = as_points(points, name="digitized points", min_count=min_count)
    S = _as_surface(surface)
    T0 = np.eye(4) if init is None else as_transform(init, name="initial transform")
    _check_options(max_iterations, tolerance, trim_fraction, max_distance_mm)
    n = len(P)
    _check_units(P, S)

    if model == "rigid" and start_query is None:
        check_not_collinear(P)
    X0 = apply(T0, P)  # rigid stage: points in the start pose; T = D @ T0
    w_all = np.full(n, 1.0 / n)
    solver = AffineSolver(P) if model == "affine" else None
    mode = _accel_mode(accelerate)
    acc = _Accelerator(P, model, T0) if mode == "besl-mckay" else None
    acc_ref = _reference_points(P)
    T = T0
    if start_query is None:
        start_query = S.closest_raw(np.ascontiguousarray(apply(T, P)))
    sq, tri, C = start_query
    history: list[float] = []
    converged = False
    used = n
    prev = None  # (T, query, used) of the last recorded pose
    for k in range(int(max_iterations) + 1):
        sel = _select(sq, trim_fraction, max_distance_mm)
        used = n if sel is None else len(sel)
        if used < min_count:
            raise KneenavError(
                f"only {used} of {n} points found a surface correspondence within the "
                f"rejection limits (need {min_count}); the start pose is too far off or "
                "max_distance_mm / trim_fraction are too strict"
            )
        rms = float(np.sqrt(np.mean(sq if sel is None else sq[sel])))
        if prev is not None and rms > history[-1]:
            # only possible when rejection changes the kept pairs: never return a pose that
            # is worse than one already reached; stop at the better one
            T, (sq, tri, C), used = prev
            converged = True
            break
        history.append(rms)
        if k > 0 and history[-2] - rms <= max(tolerance * history[-2], ABS_TOLERANCE_MM):
            converged = True
            break
        prev = (T, (sq, tri, C), used)
        if k == int(max_iterations):
            break
        Ps, Cs = (P, C) if sel is None else (P[sel], C[sel])
        if model == "rigid":
            if sel is None:
                D = _horn_unchecked(X0, C, w_all)
            else:
                D = _horn_unchecked(X0[sel], Cs, np.full(used, 1.0 / used))
            T_new = D @ T0
        else:
            T_new = solver.solve(C) if sel is None else AffineSolver(Ps).solve(Cs)
        T_try = None
        if mode == "plane" and _step_mm(T, T_new, acc_ref) < PLANE_SWITCH_MM:
            Ns = S.face_normals[tri if sel is None else tri[sel]]
            T_try = _plane_step(T, Ps, Cs, Ns, model)
        elif acc is not None:
            r = apply(T_new, Ps) - Cs
            T_try = acc.propose(T_new, float(np.sqrt(np.mean(np.einsum("ij,ij->i", r, r)))))
        if T_try is not None:
            sq_e, tri_e, C_e = S.closest_raw(np.ascontiguousarray(apply(T_try, P)))
            sel_e = _select(sq_e, trim_fraction, max_distance_mm)
            m = sq_e if sel_e is None else sq_e[sel_e]
            if len(m) >= min_count and float(np.sqrt(np.mean(m))) < rms:
                T, sq, tri, C = T_try, sq_e, tri_e, C_e
                if acc is not None:
                    acc.reset()
                continue
            if acc is not None:
                acc.reset()  # a failed guess: wait for three fresh steps before the next
        T = T_new
        sq, tri, C = S.closest_raw(np.ascontiguousarray(apply(T, P)))

    if model == "affine":
        sv = linear_singular_values(T @ invert(T0))
        if sv[-1] < AFFINE_SCALE_RANGE[0] or sv[0] > AFFINE_SCALE_RANGE[1]:
            raise KneenavError(
                f"affine ICP degenerated: it scaled the points by {np.round(sv, 3).tolist()} "
                f"(outside {AFFINE_SCALE_RANGE}), so they do not constrain an affine map "
                "(too few regions, nearly flat, or in the wrong units); digitize the missing "
                "regions or use model='rigid'"
            )
    d_all = np.sqrt(np.maximum(sq, 0.0))
    result = RegistrationResult(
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
        init=T0,
    )
    return result, (sq, tri, C)


def rigid_icp(
    points,
    surface,
    init=None,
    *,
    max_iterations: int = DEFAULT_MAX_ITERATIONS,
    tolerance: float = DEFAULT_TOLERANCE,
    trim_fraction: float | None = None,
    max_distance_mm: float | None = None,
    accelerate: str | bool | None = "plane",
) -> RegistrationResult:
    """Rigid ICP of digitized points (N x 3, mm) to a surface, each step solved by Horn.

    ``init`` (4 x 4, points -> surface) is the start pose; the result is
    ``rigid update @ init``, a proper rotation whenever ``init`` is rigid. Stops when the
    RMS drops by less than ``tolerance`` (relative) in one iteration or after
    ``max_iterations``. ``trim_fraction`` (keep that fraction of closest pairs) and
    ``max_distance_mm`` reject outliers for partial or noisy digitization; both are off
    by default, reproducing the published method exactly.

    ``accelerate`` only changes how fast the same objective (the RMS closest-point
    distance) is driven down; every accepted pose must lower the exact RMS, so the RMS
    history is monotone under all three settings:

    * ``"plane"`` (default): once the closed-form steps move the points by less than
      ``PLANE_SWITCH_MM``, each iteration also tries the point-to-plane step of the same
      correspondences and keeps it if it lowers the RMS, else takes the Horn/QR step.
      Far from the optimum the method's own steps choose the basin (on 300 sensitivity
      trials of a synthetic cohort it lands in exactly the same minima as plain ICP),
      then the sliding along the bone that makes plain ICP take 60-200 iterations is
      finished in a few (``benchmarks/bench_registration.py``);
    * ``"besl-mckay"``: Besl & McKay's extrapolation of the registration state;
    * ``None``: plain ICP, every step the closed-form Horn (or QR affine) solution.
    """
    return _icp(points, surface, init, "rigid", max_iterations, tolerance, trim_fraction,
                max_distance_mm, accelerate)[0]


def affine_icp(
    points,
    surface,
    init=None,
    *,
    max_iterations: int = DEFAULT_MAX_ITERATIONS,
    tolerance: float = DEFAULT_TOLERANCE,
    trim_fraction: float | None = None,
    max_distance_mm: float | None = None,
    accelerate: str | bool | None = "plane",
) -> RegistrationResult:
    """Generalised affine ICP: each step is the 12-parameter least-squares affine (QR).

    The QR factorisation of the design matrix is computed once per call, since the data
    points do not change between iterations (per iteration only for the kept subset when
    ``trim_fraction``/``max_distance_mm`` reject pairs). Options as for :func:`rigid_icp`.
    """
    return _icp(points, surface, init, "affine", max_iterations, tolerance, trim_fraction,
                max_distance_mm, accelerate)[0]


def register(
    points,
    surface,
    init=None,
    model: str = "affine",
    **options,
) -> RegistrationResult:
    """The method's registration: rigid ICP, then (``model="affine"``) affine ICP from it.

    Returns the last stage's result; for the affine model its ``rigid_stage`` holds the
    rigid result (each stage's ``time_s`` is its own). ``options`` are passed to both
    stages (see :func:`rigid_icp`).
    """
    if model not in MODELS:
        raise KneenavError(f"model must be 'rigid' or 'affine', got {model!r}")
    opts = dict(max_iterations=DEFAULT_MAX_ITERATIONS, tolerance=DEFAULT_TOLERANCE,
                trim_fraction=None, max_distance_mm=None, accelerate="plane")
    unknown = set(options) - set(opts)
    if unknown:
        raise KneenavError(f"unknown registration option(s) {sorted(unknown)}; "
                           f"known: {sorted(opts)}")
    opts.update(options)
    args = [opts[k] for k in ("max_iterations", "tolerance", "trim_fraction",
                              "max_distance_mm", "accelerate")]
    rigid, query = _icp(points, surface, init, "rigid", *args)
    if model == "rigid":
        return rigid
    aff, _ = _icp(points, surface, rigid.transform, "affine", *args, start_query=query)
    from dataclasses import replace

    return replace(aff, rigid_stage=rigid)
