"""What one ICP step solves: swappable registration models (strategies).

A :class:`RegistrationModel` says which family of transforms the registration searches
(rigid, affine, ...), which point layouts can constrain it, how one closed-form step is
fitted to the current correspondences, and which outcomes are degenerate. The ICP loop
(:mod:`kneenav.registration.icp`) is the same for every model.

Rigid fits compose an update with the start pose, ``T = D @ T0``, so a mirrored or scaled
start (the method's initial alignment) stays what it was and the update itself is always a
proper rigid motion. The affine model fits the whole 12-parameter transform.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np
from scipy.linalg.lapack import dpotrf as _potrf
from scipy.linalg.lapack import dpotrs as _potrs
from scipy.spatial.transform import Rotation

from ..errors import KneenavError
from ..transforms import apply, invert, linear_singular_values
from .affine import AffineSolver
from .horn import _horn_unchecked, check_not_collinear

__all__ = [
    "RegistrationModel",
    "Fitter",
    "RigidModel",
    "AffineModel",
    "RIGID",
    "AFFINE",
    "MODELS",
    "get_model",
    "AFFINE_SCALE_RANGE",
]

#: an affine stage that stretches the points beyond this range (singular values of its own
#: step) has not found an anatomical fit: it is refused rather than reported with a tiny RMS
AFFINE_SCALE_RANGE = (0.5, 2.0)


class Fitter(ABC):
    """One registration's solver for fixed data points ``P`` (factorisations cached)."""

    @abstractmethod
    def fit(self, C: np.ndarray, N: np.ndarray, sel: np.ndarray | None) -> np.ndarray:
        """The 4 x 4 pose (data -> model) minimising sum |T P_i - C_i|^2 over the pairs
        ``sel`` (None: all). ``C``: exact closest surface points; ``N``: their face normals."""

    def plane_step(self, T: np.ndarray, P: np.ndarray, C: np.ndarray,
                   N: np.ndarray) -> np.ndarray | None:
        """A point-to-plane (Chen & Medioni) proposal from the same pairs, or None."""
        return None

    def from_reference(self, ref: np.ndarray, Q: np.ndarray) -> np.ndarray | None:
        """The model's pose carrying the 4 reference points ``ref`` to ``Q`` (Besl-McKay
        extrapolation), or None when the model has no such projection."""
        return None

    def weigh(self, w: np.ndarray, name: str) -> None:
        """Weight the points (``w`` sums to 1) in every later fit and plane step."""
        raise KneenavError(f"the {name} model takes no point weights; use rigid, "
                           "rigid-damped or scaled, or leave weights out")


class WeightedFitter(Fitter):
    """A fitter that takes point weights: ``self.w`` (summing to 1; uniform until
    :meth:`weigh`) and ``self.weighted``, which keeps the unweighted path as it was."""

    weighted = False

    def weigh(self, w, name):
        self.w, self.weighted = w, True


class RegistrationModel:
    """A family of transforms the ICP searches; instances are immutable strategies.

    Subclasses set ``name``, ``min_points`` and ``rigid`` and implement :meth:`fitter`;
    :meth:`check_points` and :meth:`check_result` accept everything unless overridden."""

    name: str = "model"
    min_points: int = 3
    #: True when every step of this model is a proper rigid motion
    rigid: bool = False
    #: True when :meth:`fitter` raises what :meth:`check_points` would (ICP then skips it)
    fitter_checks_points: bool = False

    def check_points(self, P: np.ndarray) -> None:
        """Raise :class:`KneenavError` when ``P`` cannot constrain this model."""

    def fitter(self, P: np.ndarray, T0: np.ndarray) -> Fitter:
        """The solver for data points ``P`` starting from pose ``T0``."""
        raise NotImplementedError

    def check_result(self, T: np.ndarray, T0: np.ndarray) -> None:
        """Raise :class:`KneenavError` for a degenerate outcome ``T`` (reached from ``T0``)."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


def _normal_solve(J: np.ndarray, r: np.ndarray) -> np.ndarray | None:
    """Least squares by Cholesky of the small normal matrix (a proposal needs no more).

    LAPACK's potrf/potrs called directly: what scipy's cho_factor/cho_solve call, without
    their per-call checks (ICP calls this every iteration)."""
    JtJ = J.T @ J
    k = np.arange(len(JtJ))
    JtJ[k, k] += 1e-12 * JtJ[k, k].sum()
    c, info = _potrf(JtJ, lower=0, clean=0)
    if info != 0:
        return None
    x, info = _potrs(c, J.T @ r, lower=0)
    return x if info == 0 else None


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of two N x 3 arrays (np.cross's arithmetic, less overhead)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def rigid_plane_solve(X: np.ndarray, C: np.ndarray, N: np.ndarray, w: np.ndarray | None = None):
    """The 6-parameter linearised point-to-plane least squares carrying points X towards the
    tangent planes (C, N): (centroid of X, [rotation vector, translation]), or None;
    ``w``: per-point weights (summing to 1), the weighted centroid then."""
    if w is None:
        c0 = X.mean(axis=0)
        J = np.hstack([_cross(X - c0, N), N])
        sol = _normal_solve(J, np.einsum("ij,ij->i", C - X, N))
    else:
        c0 = w @ X
        sw = np.sqrt(w)[:, None]
        J = np.hstack([_cross(X - c0, N), N]) * sw
        sol = _normal_solve(J, np.einsum("ij,ij->i", C - X, N) * sw[:, 0])
    if sol is None or not np.isfinite(sol).all():
        return None
    return c0, sol


def rigid_plane_pose(c0: np.ndarray, sol: np.ndarray, fraction: float = 1.0) -> np.ndarray:
    """The rigid update D of a :func:`rigid_plane_solve` solution, scaled by ``fraction``
    (rotation vector and translation alike) and re-orthonormalised about the centroid."""
    R = Rotation.from_rotvec(fraction * sol[:3]).as_matrix()
    D = np.eye(4)
    D[:3, :3] = R
    D[:3, 3] = c0 + fraction * sol[3:] - R @ c0
    return D


def rigid_plane_update(X: np.ndarray, C: np.ndarray, N: np.ndarray,
                       w: np.ndarray | None = None) -> np.ndarray | None:
    """Linearised point-to-plane rigid update D (small angles) carrying points X towards the
    tangent planes (C, N): the 6-parameter least squares, re-orthonormalised."""
    solved = rigid_plane_solve(X, C, N, w)
    return None if solved is None else rigid_plane_pose(*solved)


class _RigidFitter(WeightedFitter):
    def __init__(self, P: np.ndarray, T0: np.ndarray) -> None:
        self.T0 = T0
        self.X0 = apply(T0, P)  # points in the start pose: T = D @ T0
        self.w = np.full(len(P), 1.0 / len(P))
        self.ref0 = None

    def fit(self, C, N, sel):
        if sel is None:
            D = _horn_unchecked(self.X0, C, self.w)
        else:
            D = _horn_unchecked(self.X0[sel], C[sel], np.full(len(sel), 1.0 / len(sel)))
        return D @ self.T0

    def plane_step(self, T, P, C, N):
        D = rigid_plane_update(apply(T, P), C, N, self.w if self.weighted else None)
        return None if D is None else D @ T

    def from_reference(self, ref, Q):
        if self.ref0 is None or self.ref0[0] is not ref:
            self.ref0 = (ref, apply(self.T0, ref))
        return _horn_unchecked(self.ref0[1], Q, np.full(len(Q), 1.0 / len(Q))) @ self.T0


class RigidModel(RegistrationModel):
    """Rotation and translation (Horn's quaternion solution each step): 6 DOF."""

    name = "rigid"
    min_points = 3
    rigid = True

    def check_points(self, P):
        check_not_collinear(P)

    def fitter(self, P, T0):
        return _RigidFitter(P, T0)


class _AffineFitter(Fitter):
    def __init__(self, P: np.ndarray, T0: np.ndarray) -> None:
        self.solver = AffineSolver(P)
        self.P = P
        self.det0 = np.linalg.det(T0[:3, :3])

    def fit(self, C, N, sel):
        if sel is None:
            return self.solver.solve(C)
        return AffineSolver(self.P[sel]).solve(C[sel])

    def plane_step(self, T, P, C, N):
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
        if not np.isfinite(out).all() or np.linalg.det(out[:3, :3]) * self.det0 <= 0:
            return None
        return out

    def from_reference(self, ref, Q):
        A = (Q[1:] - Q[0]).T / np.linalg.norm(ref[1] - ref[0])
        T = np.eye(4)
        T[:3, :3] = A
        T[:3, 3] = Q[0] - A @ ref[0]
        return T


class AffineModel(RegistrationModel):
    """The generalised 12-parameter affine map (QR least squares each step)."""

    name = "affine"
    min_points = 4
    rigid = False
    fitter_checks_points = True  # its AffineSolver refuses what check_points refuses

    def check_points(self, P):
        AffineSolver(P)  # refuses fewer than 4 or coplanar points

    def fitter(self, P, T0):
        return _AffineFitter(P, T0)

    def check_result(self, T, T0):
        step = T @ invert(T0)
        sv = linear_singular_values(step)
        if sv[-1] < AFFINE_SCALE_RANGE[0] or sv[0] > AFFINE_SCALE_RANGE[1]:
            raise KneenavError(
                f"affine ICP degenerated: it scaled the points by {np.round(sv, 3).tolist()} "
                f"(outside {AFFINE_SCALE_RANGE}), so they do not constrain an affine map "
                "(too few regions, nearly flat, or in the wrong units); digitize the missing "
                "regions or use model='rigid'"
            )
        if np.linalg.det(step[:3, :3]) <= 0:
            raise KneenavError(
                "affine ICP degenerated: its step reflects the points (det < 0), which no "
                "bone deformation does; the points are too few or too flat to constrain an "
                "affine map: digitize more regions or use model='rigid'"
            )


RIGID = RigidModel()
AFFINE = AffineModel()
#: the models known by name (``register(..., model="affine")``)
MODELS: dict[str, RegistrationModel] = {"rigid": RIGID, "affine": AFFINE}


def get_model(model) -> RegistrationModel:
    """A model by name (see :data:`MODELS`) or a :class:`RegistrationModel` instance."""
    if isinstance(model, RegistrationModel):
        return model
    if isinstance(model, str) and model in MODELS:
        return MODELS[model]
    raise KneenavError(
        f"model must be one of {sorted(MODELS)} or a RegistrationModel, got {model!r}"
    )
