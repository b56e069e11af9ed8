"""Iterative closest point: rigid (Horn) and generalised affine (QR least squares).

Each iteration pairs every data point with its exact closest point on the surface,
records the RMS of those distances, and re-solves the transform in closed form against
them. Because the closed-form step can only lower the paired error and re-pairing can
only lower it further, the RMS never increases (Besl & McKay 1992; the affine
generalisation keeps this property).
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from ..errors import KneenavError
from ..surface import MIN_EXTENT_MM, Surface
from ..transforms import apply, as_points, as_transform, linear_singular_values
from .horn import _weights
from .models import AFFINE, RIGID, Fitter, RegistrationModel, get_model
from .result import RegistrationResult

__all__ = ["icp", "rigid_icp", "affine_icp", "register", "next_stage", "DEFAULT_TOLERANCE",
           "DEFAULT_MAX_ITERATIONS"]

#: stop when the RMS falls by less than this fraction of itself in one iteration
DEFAULT_TOLERANCE = 1e-5
DEFAULT_MAX_ITERATIONS = 200
#: ... or by less than this many mm (exact, noise-free data converge towards RMS 0)
ABS_TOLERANCE_MM = 1e-9


def _as_surface(surface) -> Surface:
    s = getattr(surface, "surface", surface)  # an atlas carries its Surface
    if not isinstance(s, Surface):
        raise KneenavError(
            f"expected a kneenav.Surface to register to, got {type(surface).__name__}"
        )
    return s


#: points spanning more than this multiple of the surface are in the wrong units
MAX_EXTENT_RATIO = 20.0
#: digitized points must span at least this (mm): a smaller patch cannot fix a femur's pose,
#: and points in cm or inches (a distal femur then spans 3-9 units) are caught here
MIN_POINTS_EXTENT_MM = 20.0
#: a start pose must not scale the points by more than this factor either way
MAX_INIT_SCALE = 2.0


def _check_units(P: np.ndarray, S: Surface) -> None:
    """Refuse points whose size says they are not in millimetres (or cover too small a patch)."""
    extent = float(np.ptp(P, axis=0).max())
    if extent < 0.01:  # not even a femur in metres (30-90 mm = 0.03-0.09 m)
        raise KneenavError(
            f"the {len(P)} digitized points span only {extent:.3g} units: they are (nearly) all "
            "the same point; was the stylus held still, or the file written with one point "
            "repeated?"
        )
    if extent < MIN_EXTENT_MM:
        raise KneenavError(
            f"the digitized points span only {extent:.4g} units; kneenav works in millimetres "
            "and this looks like metres: multiply the points by 1000"
        )
    if extent < MIN_POINTS_EXTENT_MM:
        raise KneenavError(
            f"the digitized points span only {extent:.3g} units: points in millimetres must "
            f"cover at least {MIN_POINTS_EXTENT_MM:.0f} mm of bone to fix its pose. Points in "
            "cm or inches? Convert them to mm (x10 or x25.4); else digitize a wider area"
        )
    if extent > MAX_EXTENT_RATIO * S.extent_mm:
        raise KneenavError(
            f"the digitized points span {extent:.4g} units but the surface only "
            f"{S.extent_mm:.4g} mm: points and surface are in different units"
        )


def _check_init(T0: np.ndarray) -> None:
    sv = linear_singular_values(T0)
    if sv[-1] < 1.0 / MAX_INIT_SCALE or sv[0] > MAX_INIT_SCALE:
        raise KneenavError(
            f"the start pose scales the points by {np.round(sv, 4).tolist()}: a start must be "
            f"a pose in mm (scales within 1/{MAX_INIT_SCALE:g}-{MAX_INIT_SCALE:g}, as the "
            "landmark alignment's AP/ML ratios are); a start in other units would collapse "
            "the points onto the surface with a meaningless small RMS"
        )


def _is_real(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)


def _check_options(max_iterations, tolerance, trim_fraction, max_distance_mm) -> int:
    """Validate the ICP options; returns max_iterations as an int."""
    if not (isinstance(max_iterations, (int, np.integer)) and not isinstance(max_iterations, bool)
            or (_is_real(max_iterations) and np.isfinite(max_iterations)
                and float(max_iterations).is_integer())):
        raise KneenavError(
            f"max_iterations must be a whole number of iterations, got {max_iterations!r}"
        )
    if int(max_iterations) < 1 or int(max_iterations) > 100_000:
        raise KneenavError(f"max_iterations must lie in 1-100000, got {max_iterations!r}")
    if not (_is_real(tolerance) and np.isfinite(tolerance) and tolerance >= 0):
        raise KneenavError(
            f"tolerance must be a non-negative relative RMS change, got {tolerance!r}"
        )
    if trim_fraction is not None and not (
        _is_real(trim_fraction) and 0.1 <= trim_fraction <= 1.0
    ):
        raise KneenavError(
            f"trim_fraction must be None or a number in [0.1, 1] (fraction of points kept), "
            f"got {trim_fraction!r}"
        )
    if max_distance_mm is not None and not (
        _is_real(max_distance_mm) and np.isfinite(max_distance_mm) and max_distance_mm > 0
    ):
        raise KneenavError(
            f"max_distance_mm must be None or a positive distance in mm, got {max_distance_mm!r}"
        )
    return int(max_iterations)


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
    mm that fix an affine transform and, projected by the model's fitter, a rigid one.
    When the last two state steps point the same way (within 10 deg), the state is
    extrapolated along them to where a line or parabola through the last three RMS values
    predicts the minimum. The loop evaluates the extrapolated pose and keeps it only if its
    RMS is lower than the current one, so the RMS stays monotone.
    """

    MAX_ANGLE_DEG = 10.0
    MAX_STEP = 25.0

    def __init__(self, P: np.ndarray, fitter: Fitter) -> None:
        self.ref = _reference_points(P)
        self.fitter = fitter
        self.reset()

    def reset(self) -> None:
        self.q: list[np.ndarray] = []
        self.d: list[float] = []

    def propose(self, T: np.ndarray, d: float) -> np.ndarray | None:
        self.q.append(apply(T, self.ref).ravel())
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
        Q = (self.q[2] + step * dq1 / n1).reshape(4, 3)
        return self.fitter.from_reference(self.ref, Q)


ACCELERATIONS = ("plane", "besl-mckay", None)


def _accel_mode(accelerate) -> str | None:
    if accelerate is True:
        return "plane"
    if accelerate is False or accelerate is None:
        return None
    if not isinstance(accelerate, str) or accelerate not in ACCELERATIONS:
        raise KneenavError(f"accelerate must be one of {ACCELERATIONS}, got {accelerate!r}")
    return accelerate


#: point-to-plane trials start once a closed-form step moves the points less than this
#: (RMS, mm) ...
PLANE_SWITCH_MM = 2.0
#: ... and a trial is kept only if it moves the points by at most this much (RMS, mm): far
#: from the optimum the method's own steps choose the basin (an unbounded plane step rotated
#: one protocol start 11 deg into a false basin)
PLANE_MAX_MOVE_MM = 2.0


#: ``normals`` of the point-to-plane linearisation: the closest face's normal, or the
#: direction from the closest point to the point (the gradient of the exact distance)
NORMALS = ("face", "closest")
#: the linearisation ICP uses when none is named
DEFAULT_NORMALS = "face"


def closest_normals(X: np.ndarray, C: np.ndarray, N: np.ndarray) -> np.ndarray:
    """Unit directions from the closest points ``C`` to the points ``X``, turned to the side
    of the closest faces' normals ``N`` (``N`` itself for a point on the surface).

    The exact point-to-surface distance changes, to first order, along this direction, not
    along the face normal when the closest point lies on an edge or a vertex: on a faceted
    or noisy mesh the face-normal planes pull the point-to-plane step off the closest-point
    optimum (measured: an MRI atlas fitted to a femur's 28,800 face centres, each
    face-normal step raised the RMS and ICP crept 269 iterations; with these directions it
    converged in 9, to the same RMS and scales)."""
    r = X - C
    d = np.sqrt(np.einsum("ij,ij->i", r, r))
    on = d <= 1e-9
    u = r / np.where(on, 1.0, d)[:, None]
    u[on] = N[on]
    u[np.einsum("ij,ij->i", u, N) < 0] *= -1.0
    return u


def _reference_points(P: np.ndarray) -> np.ndarray:
    """Centroid and one RMS radius along each axis: four points that track a transform."""
    c = P.mean(axis=0)
    L = float(np.sqrt(np.mean(np.sum((P - c) ** 2, axis=1)))) or 1.0
    return np.vstack([c, c + L * np.eye(3)])


def _step_mm(T_a: np.ndarray, T_b: np.ndarray, ref: np.ndarray) -> float:
    """RMS displacement (mm) of the reference points between two poses."""
    d = apply(T_a, ref) - apply(T_b, ref)
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def _rms(sq: np.ndarray, sel: np.ndarray | None, w: np.ndarray | None) -> float:
    """RMS closest-point distance of the kept pairs, weighted when ``w`` is given (weights
    come without rejection: ``_icp`` refuses the two together, so then ``sel`` is None)."""
    if w is not None:
        return float(np.sqrt(max(w @ sq, 0.0)))
    return float(np.sqrt(np.mean(sq if sel is None else sq[sel])))


def _check_kept(model: RegistrationModel, P: np.ndarray, sel: np.ndarray, n: int) -> None:
    """Rejection may keep a degenerate subset (a line, a plane) that fits anything."""
    try:
        model.check_points(P[sel])
    except KneenavError as exc:
        raise KneenavError(
            f"the {len(sel)} of {n} points kept by trim_fraction / max_distance_mm cannot "
            f"constrain a {model.name} fit ({exc}); relax the rejection or digitize more "
            "regions"
        ) from None


def _icp(
    points,
    surface,
    init,
    model,
    max_iterations: int,
    tolerance: float,
    trim_fraction: float | None,
    max_distance_mm: float | None,
    accelerate: str | bool | None = "plane",
    start_query: tuple | None = None,
    weights=None,
    normals: str | None = None,
) -> tuple[RegistrationResult, tuple]:
    """The ICP loop; also returns the last closest-point query (valid at the result).

    ``start_query`` is a closest-point query already made at ``init`` (register() hands
    the rigid stage's last one to the next stage instead of repeating it). ``weights``
    (one per point, e.g. the areas of a mesh's faces whose centres are the points) make
    every fit and the RMS weighted; None: all points count alike. ``normals``: see
    :data:`NORMALS` and :func:`closest_normals`.
    """
    t0 = time.perf_counter()
    M = get_model(model)
    P = as_points(points, name="digitized points", min_count=M.min_points)
    S = _as_surface(surface)
    T0 = np.eye(4) if init is None else as_transform(init, name="initial transform")
    max_iterations = _check_options(max_iterations, tolerance, trim_fraction, max_distance_mm)
    n = len(P)
    _check_units(P, S)
    _check_init(T0)
    mode = _accel_mode(accelerate)
    normals = DEFAULT_NORMALS if normals is None else normals
    if normals not in NORMALS:
        raise KneenavError(f"normals must be one of {NORMALS}, got {normals!r}")
    w = None if weights is None else _weights(weights, n)
    if w is not None:
        if mode == "besl-mckay" or trim_fraction is not None or max_distance_mm is not None:
            raise KneenavError("point weights work without rejection (trim_fraction, "
                               "max_distance_mm) and with accelerate='plane' or None")
        M.check_points(P[w > 0])  # the points that carry weight must constrain the model
    elif not getattr(M, "fitter_checks_points", False) and (start_query is None
                                                             or not M.rigid):
        M.check_points(P)
    fitter = M.fitter(P, T0)
    if w is not None:
        fitter.weigh(w, M.name)
    acc = _Accelerator(P, fitter) if mode == "besl-mckay" else None
    acc_ref = _reference_points(P)
    T = T0
    track = S.tracker(n)  # exact closest points, warm-started from the last iteration's
    if start_query is None:
        start_query = track.query(apply(T, P))
    sq, tri, C = start_query
    history: list[float] = []
    converged = False
    used = n
    prev = None  # (T, query, used) of the last recorded pose
    for k in range(max_iterations + 1):
        sel = _select(sq, trim_fraction, max_distance_mm)
        used = n if sel is None else len(sel)
        if used < M.min_points:
            raise KneenavError(
                f"only {used} of {n} points found a surface correspondence within the "
                f"rejection limits (need {M.min_points}); the start pose is too far off or "
                "max_distance_mm / trim_fraction are too strict"
            )
        if sel is not None:
            _check_kept(M, P, sel, n)
        rms = _rms(sq, sel, w)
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
        if k == max_iterations:
            break
        N = S.face_normals[tri]
        if normals == "closest":
            N = closest_normals(apply(T, P), C, N)
        T_new = fitter.fit(C, N, sel)
        T_try = None
        if mode == "plane" and _step_mm(T, T_new, acc_ref) < PLANE_SWITCH_MM:
            T_try = (fitter.plane_step(T, P, C, N) if sel is None
                     else fitter.plane_step(T, P[sel], C[sel], N[sel]))
            if T_try is not None and _step_mm(T, T_try, acc_ref) > PLANE_MAX_MOVE_MM:
                T_try = None
        elif acc is not None:
            r = apply(T_new, P) - C
            d = np.einsum("ij,ij->i", r, r)
            T_try = acc.propose(T_new, float(np.sqrt(np.mean(d if sel is None else d[sel]))))
        if T_try is not None:
            sq_e, tri_e, C_e = track.query(apply(T_try, P))
            sel_e = _select(sq_e, trim_fraction, max_distance_mm)
            kept = len(sq_e) if sel_e is None else len(sel_e)
            if kept >= M.min_points and _rms(sq_e, sel_e, w) < rms:
                T, sq, tri, C = T_try, sq_e, tri_e, C_e
                if acc is not None:
                    acc.reset()
                continue
            if acc is not None:
                acc.reset()  # a failed guess: wait for three fresh steps before the next
        T = T_new
        sq, tri, C = track.query(apply(T, P))

    M.check_result(T, T0)
    d_all = np.sqrt(np.maximum(sq, 0.0))
    result = RegistrationResult(
        transform=T,
        rms=history[-1],
        iterations=len(history) - 1,
        converged=converged,
        rms_history=tuple(history),
        model=M.name,
        n_points=n,
        n_correspondences=used,
        p95_distance_mm=float(np.percentile(d_all, 95)),
        max_distance_mm=float(d_all.max()),
        time_s=time.perf_counter() - t0,
        init=T0,
    )
    return result, (sq, tri, C)


_OPTIONS = ("max_iterations", "tolerance", "trim_fraction", "max_distance_mm", "accelerate")


def _options(options: dict) -> list:
    opts = dict(max_iterations=DEFAULT_MAX_ITERATIONS, tolerance=DEFAULT_TOLERANCE,
                trim_fraction=None, max_distance_mm=None, accelerate="plane")
    unknown = set(options) - set(opts)
    if unknown:
        raise KneenavError(f"unknown registration option(s) {sorted(unknown)}; "
                           f"known: {sorted(opts)}")
    opts.update(options)
    return [opts[k] for k in _OPTIONS]


def icp(points, surface, init=None, model="rigid", *, weights=None,
        normals: str | None = None, **options) -> RegistrationResult:
    """ICP of digitized points (N x 3, mm) to a surface with any registration model.

    ``model`` is a name in :data:`~kneenav.registration.models.MODELS` or a
    :class:`~kneenav.registration.models.RegistrationModel`; ``init`` (4 x 4, points ->
    surface) is the start pose. ``weights`` (N non-negative numbers): each point's share
    of every fit and of the RMS, e.g. the face areas when the points are a mesh's face
    centres, so the fit integrates over the surface instead of depending on a sample
    (rigid, damped rigid and scaled models). ``normals="closest"`` linearises the
    point-to-plane steps along the closest-point directions instead of the face normals
    (:func:`closest_normals`): the same optimum, reached in far fewer steps on a faceted
    mesh. Options as for :func:`rigid_icp`.
    """
    return _icp(points, surface, init, model, *_options(options), weights=weights,
                normals=normals)[0]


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
      correspondences and keeps it if it moves the points by at most ``PLANE_MAX_MOVE_MM``
      and lowers the RMS, else takes the Horn/QR step. Far from the optimum the method's
      own steps choose the basin;
    * ``"besl-mckay"``: Besl & McKay's extrapolation of the registration state;
    * ``None``: plain ICP, every step the closed-form Horn (or QR affine) solution.
    """
    return _icp(points, surface, init, RIGID, max_iterations, tolerance, trim_fraction,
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
    return _icp(points, surface, init, AFFINE, max_iterations, tolerance, trim_fraction,
                max_distance_mm, accelerate)[0]


def register(
    points,
    surface,
    init=None,
    model="affine",
    **options,
) -> RegistrationResult:
    """The staged registration: rigid ICP, then (for a non-rigid ``model``) that model's ICP
    from the rigid result.

    Returns the last stage's result; for a non-rigid model its ``rigid_stage`` holds the
    rigid result (each stage's ``time_s`` is its own). ``options`` are passed to both
    stages (see :func:`rigid_icp`). For the method's whole workflow (alignment, verdict),
    see :mod:`kneenav.method`.
    """
    M = get_model(model)
    args = _options(options)
    rigid, query = _icp(points, surface, init, RIGID, *args)
    if M.rigid:
        return rigid if M is RIGID else _icp(points, surface, rigid.transform, M, *args,
                                             start_query=query)[0]
    return next_stage(points, surface, rigid, M, query=query, **options)


def next_stage(points, surface, rigid: RegistrationResult, model="affine", *,
               query: tuple | None = None, **options) -> RegistrationResult:
    """The non-rigid stage started from a finished rigid stage (kept as ``rigid_stage``)."""
    M = get_model(model)
    res, _ = _icp(points, surface, rigid.transform, M, *_options(options), start_query=query)
    return replace(res, rigid_stage=rigid)
