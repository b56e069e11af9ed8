"""The scaled-rigid (9-DOF) registration model: rotation, translation and one scale per axis.

``T = [diag(s) R | t] @ T0``: after the start pose ``T0``, a rotation, then one scale along
each axis of the **model's** frame (no shear), then a translation. When the model (an atlas)
is given in its own anatomical frame, the three scales keep their anatomical meaning (ML,
AP, shaft length), which an affine fit's singular values do not. Each ICP step is the exact
weighted least-squares fit (:func:`scaled_rigid_fit`: Horn's similarity solution refined by
damped Gauss-Newton over rotation and log-scales; the translation is eliminated by centring).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import KneenavError
from ..transforms import apply, as_points, as_transform, invert, is_rigid
from .affine import AffineSolver
from .damped import shortened
from .horn import _horn_unchecked, _weights
from .models import AFFINE_SCALE_RANGE, MODELS, RegistrationModel, WeightedFitter

__all__ = ["scaled_rigid_fit", "axis_scales", "ScaledRigidModel", "SCALED"]

_MAX_STEPS = 100


def _skew_rows(Q: np.ndarray) -> np.ndarray:
    """N x 3 x 3 cross-product matrices [q]x."""
    z = np.zeros(len(Q))
    return np.stack([np.stack([z, -Q[:, 2], Q[:, 1]], 1),
                     np.stack([Q[:, 2], z, -Q[:, 0]], 1),
                     np.stack([-Q[:, 1], Q[:, 0], z], 1)], 1)


def _tie_matrix(free) -> np.ndarray:
    """3 x k map from the free log-scales to all three (a tied axis: their mean)."""
    free = np.asarray(free, bool)
    k = int(free.sum())
    B = np.zeros((3, k))
    B[np.flatnonzero(free), np.arange(k)] = 1.0
    B[~free] = 1.0 / k
    return B


#: above this many pairs, the fit runs on 12 pairs with the same second moments
_MOMENT_POINTS = 12


def _moments(A: np.ndarray, B: np.ndarray, w: np.ndarray):
    """12 centred pairs, equally weighted, with the weighted second moments of the centred
    pairs (A, B). The cost sum w |s * (R a) - b|^2 and Horn's start depend on the pairs
    through those moments alone, so the fit is the same, and each damped Gauss-Newton
    step no longer costs in proportion to the number of points."""
    Z = np.hstack([A, B])
    with np.errstate(over="ignore", invalid="ignore"):  # a diverged fit: caught below
        C = (Z * w[:, None]).T @ Z  # 6 x 6 joint second moment
    if not np.isfinite(C).all():
        raise KneenavError("the scaled-rigid fit diverged (non-finite points): the start is "
                           "too far off for a scaled fit")
    lam, V = np.linalg.eigh(C)
    Y = V * np.sqrt(6.0 * np.maximum(lam, 0.0))  # columns: sqrt(6 lambda_k) v_k
    Zv = np.vstack([Y.T, -Y.T])  # +-: zero mean, (1/12) sum z z^T = C
    return Zv[:, :3], Zv[:, 3:], np.full(12, 1.0 / 12)


def _solve(a, b, w, R=None, s=None, free=(True, True, True)):
    """(R, s, t) minimising sum w |s * (R a) + t - b|^2 (no input checks); axes not
    ``free`` take the geometric mean of the free scales."""
    Bt = _tie_matrix(free)
    ca, cb = w @ a, w @ b
    A, B = a - ca, b - cb
    if len(A) > _MOMENT_POINTS:
        A, B, w = _moments(A, B, w)
    if R is None:
        H = _horn_unchecked(A, B, w, scale=True)
        k = np.cbrt(abs(np.linalg.det(H[:3, :3])))
        if not (np.isfinite(k) and k > 0):
            raise KneenavError("the scaled-rigid fit degenerated (no positive scale fits "
                               "these pairs): the start is too far off for a scaled fit")
        R, s = H[:3, :3] / k, np.full(3, k)
    s = np.exp(Bt @ np.linalg.lstsq(Bt, np.log(s), rcond=None)[0])
    sw = np.sqrt(w)[:, None]

    def cost(R, s):
        r = (A @ R.T) * s - B
        return float(np.sum(w[:, None] * r * r))

    c = cost(R, s)
    lam = 1e-9
    scale2 = float(np.sum(w[:, None] * A * A)) or 1.0
    for _ in range(_MAX_STEPS):
        Q = A @ R.T
        r = (Q * s - B) * sw
        Jw = -s[None, :, None] * _skew_rows(Q)  # d r / d omega (left-multiplied rotation)
        Js = np.zeros((len(A), 3, 3))
        Js[:, [0, 1, 2], [0, 1, 2]] = Q * s  # d r / d log s
        J = (np.concatenate([Jw, Js @ Bt], axis=2) * sw[:, :, None]).reshape(-1, 3 + len(Bt.T))
        g = J.T @ r.reshape(-1)
        H = J.T @ J
        while True:
            try:
                step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-30), g)
            except np.linalg.LinAlgError:
                step = np.zeros(len(g))
            R_n = Rotation.from_rotvec(step[:3]).as_matrix() @ R
            s_n = s * np.exp(Bt @ step[3:])
            c_n = cost(R_n, s_n)
            if c_n <= c or lam > 1e6:
                break
            lam *= 10.0
        if c_n > c:
            break
        done = np.abs(step).max() < 1e-13 or c - c_n <= 1e-16 * scale2
        R, s, c = R_n, s_n, c_n
        lam = max(lam / 10.0, 1e-12)
        if done:
            break
    t = cb - s * (R @ ca)
    return R, s, t


def _matrix(R, s, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = s[:, None] * R
    T[:3, 3] = t
    return T


def scaled_rigid_fit(source, target, weights=None, free_axes=(True, True, True)) -> np.ndarray:
    """Best 4 x 4 ``[diag(s) R | t]`` minimising sum w |T source - target|^2 (9 DOF).

    The scales act along the *target's* axes after the rotation; no shear, no reflection.
    An axis not in ``free_axes`` takes the geometric mean of the free axes' scales (e.g. a
    bone's length scale tied to its width where only a piece of shaft is seen). Needs >= 4
    non-coplanar source points (a scale along a plane's normal is undetermined).
    """
    a = as_points(source, name="source points", min_count=4)
    b = as_points(target, name="target points", min_count=4)
    if a.shape != b.shape:
        raise KneenavError(f"source and target must pair up: shapes {a.shape} and {b.shape}")
    w = _weights(weights, len(a))
    AffineSolver(a)  # refuses coplanar source points
    return _matrix(*_solve(a, b, w, free=_free(free_axes)))


def _free(free_axes) -> tuple:
    f = tuple(bool(v) for v in free_axes)
    if len(f) != 3 or not any(f):
        raise KneenavError(f"free_axes must be 3 booleans with at least one True, got {free_axes}")
    return f


def axis_scales(T, T0=None) -> np.ndarray:
    """The three model-axis scales of a scaled-rigid pose ``T`` reached from start ``T0``."""
    step = np.asarray(T, float) if T0 is None else np.asarray(T, float) @ invert(T0)
    return np.linalg.norm(step[:3, :3], axis=1)


class _ScaledFitter(WeightedFitter):
    def __init__(self, P: np.ndarray, T0: np.ndarray, free: tuple) -> None:
        self.free = free
        self.T0 = T0
        self.X0 = apply(T0, P)
        self.w = np.full(len(P), 1.0 / len(P))
        self.Rs = None  # warm start: the previous step's rotation and scales

    def fit(self, C, N, sel):
        X, w = (self.X0, self.w) if sel is None else (
            self.X0[sel], np.full(len(sel), 1.0 / len(sel)))
        Cs = C if sel is None else C[sel]
        R, s, t = _solve(X, Cs, w, *(self.Rs or (None, None)), free=self.free)
        self.Rs = (R, s)
        return _matrix(R, s, t) @ self.T0

    def plane_step(self, T, P, C, N):
        # linearised point-to-plane in the model's own parameters, so the step stays in the
        # family: rotate (omega), rescale (the free log-scales; a tied axis follows their
        # mean) and translate the current pose; a long step is shortened, not dropped
        L = T @ invert(self.T0)
        s = np.linalg.norm(L[:3, :3], axis=1)
        R = L[:3, :3] / s[:, None]
        Q = apply(self.T0, P) @ R.T
        X = Q * s + L[:3, 3]
        Bt = _tie_matrix(self.free)
        J = np.hstack([np.cross(Q, N * s), (N * (Q * s)) @ Bt, N])
        r = np.einsum("ij,ij->i", C - X, N)
        if self.weighted:
            sw = np.sqrt(self.w)
            J, r = J * sw[:, None], r * sw
        JtJ = J.T @ J
        JtJ[np.diag_indices_from(JtJ)] += 1e-12 * np.trace(JtJ)
        try:
            sol = np.linalg.solve(JtJ, J.T @ r)
        except np.linalg.LinAlgError:
            return None
        if not np.isfinite(sol).all():
            return None
        k = Bt.shape[1]

        def pose(a):
            R_n = Rotation.from_rotvec(a * sol[:3]).as_matrix() @ R
            s_n = s * np.exp(Bt @ (a * sol[3:3 + k]))
            # the translation absorbs the rotation/scale about the model origin
            return _matrix(R_n, s_n, L[:3, 3] + a * sol[3 + k:]) @ self.T0

        return shortened(pose, T, P, w=self.w if self.weighted else None)


class ScaledRigidModel(RegistrationModel):
    """Rotation, translation and one scale per model axis, no shear (9 DOF).

    ``free_axes`` (x, y, z of the model): an axis set False takes the geometric mean of
    the others' scales (7 or 8 DOF), for pieces that cannot constrain it. ``about``: the
    rigid pose the fit is composed with, ``T = [diag(s) R | t] @ about``, when the ICP is
    started elsewhere (a refit started at an earlier fit's scaled pose); default: the
    start pose.
    """

    name = "scaled"
    min_points = 4
    rigid = False

    def __init__(self, free_axes=(True, True, True), about=None) -> None:
        object.__setattr__(self, "free_axes", _free(free_axes))
        if about is not None:
            about = as_transform(about, name="the pose a scaled fit is composed with")
            if not is_rigid(about):
                raise KneenavError("about must be a rigid pose (a proper rotation and a "
                                   "translation): the scales are measured against it")
        object.__setattr__(self, "about", about)

    def __setattr__(self, name, value):
        raise AttributeError("ScaledRigidModel is immutable")

    def __repr__(self) -> str:
        about = "" if self.about is None else f", about={np.round(self.about, 4).tolist()}"
        return f"ScaledRigidModel(free_axes={self.free_axes}{about})"

    def check_points(self, P):
        AffineSolver(P)  # refuses fewer than 4 or coplanar points

    def fitter(self, P, T0):
        return _ScaledFitter(P, T0 if self.about is None else self.about, self.free_axes)

    def check_result(self, T, T0):
        s = axis_scales(T, T0 if self.about is None else self.about)
        if s.min() < AFFINE_SCALE_RANGE[0] or s.max() > AFFINE_SCALE_RANGE[1]:
            raise KneenavError(
                f"scaled-rigid ICP degenerated: it scaled the model axes by "
                f"{np.round(s, 3).tolist()} (outside {AFFINE_SCALE_RANGE}); the points do "
                "not constrain three scales (too short or flat a piece): use model='rigid'"
            )


SCALED = ScaledRigidModel()
MODELS.setdefault(SCALED.name, SCALED)  # register(..., model="scaled")
