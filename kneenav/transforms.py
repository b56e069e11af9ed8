"""4 x 4 homogeneous transforms and point arrays (millimetres, degrees).

Every transform in kneenav maps *data* coordinates into *model* coordinates:
``apply(T, points)`` takes points measured on the patient (stylus, patient model)
and returns where they land in the atlas.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import KneenavError

__all__ = [
    "as_point",
    "as_points",
    "as_transform",
    "apply",
    "apply_direction",
    "apply_normal",
    "invert",
    "compose",
    "from_rotation_translation",
    "rotation_about_axis",
    "random_unit_vector",
    "perturbation",
    "is_rigid",
    "linear_singular_values",
    "rotation_angle_deg",
    "translation_mm",
]


def _real(x, name: str, what: str) -> np.ndarray:
    """``x`` as a float64 array; complex (even with a zero imaginary part: a sign of a wrong
    computation upstream) and boolean values are refused, never silently cast."""
    try:
        a = np.asarray(x)
        if a.dtype.kind == "c":
            raise KneenavError(f"{name} are complex numbers: they must be {what}, real")
        if a.dtype.kind == "b":
            raise KneenavError(f"{name} are true/false values: they must be {what}")
        return a.astype(float)
    except (TypeError, ValueError, OverflowError) as exc:
        if isinstance(exc, KneenavError):
            raise
        raise KneenavError(f"{name} must be {what} ({str(exc)[:120]})") from None


def as_points(points, *, name: str = "points", min_count: int = 1) -> np.ndarray:
    """Validate an N x 3 array of finite coordinates in millimetres and return it as float64."""
    p = _real(points, name, "numeric N x 3 coordinates in mm")
    if p.ndim == 1 and p.shape[0] == 3:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 3:
        raise KneenavError(
            f"{name} must have shape (N, 3) (one x, y, z row per point, mm); got shape {p.shape}"
        )
    bad = ~np.isfinite(p).all(axis=1)
    if bad.any():
        idx = np.flatnonzero(bad)[:5].tolist()
        raise KneenavError(
            f"{name} contain {int(bad.sum())} row(s) with NaN or inf (first rows {idx}); "
            "remove or re-digitize them"
        )
    if p.shape[0] < min_count:
        raise KneenavError(f"{name}: need at least {min_count} points, got {p.shape[0]}")
    return p


def as_point(v, *, name: str = "point") -> np.ndarray:
    """Validate one point (or direction) of 3 finite coordinates in mm; returns shape (3,)."""
    a = _real(v, name, "3 finite coordinates (mm)")
    if a.size != 3:
        raise KneenavError(f"{name} must be one point: 3 coordinates (mm); got shape {a.shape}")
    a = a.reshape(3)
    if not np.isfinite(a).all():
        raise KneenavError(f"{name} must be 3 finite coordinates (mm), not NaN or inf; got {v!r}")
    return a


def as_transform(T, *, name: str = "transform") -> np.ndarray:
    """Validate a finite, invertible 4 x 4 homogeneous matrix with bottom row [0 0 0 1]."""
    M = _real(T, name, "a numeric 4 x 4 matrix")
    if M.shape != (4, 4):
        raise KneenavError(f"{name} must be a 4 x 4 homogeneous matrix; got shape {M.shape}")
    if not np.isfinite(M).all():
        raise KneenavError(f"{name} contains NaN or inf")
    if not np.allclose(M[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        hint = ("; its last column is [0, 0, 0, 1]: is it transposed (column-major)? kneenav "
                "reads 4 x 4s row by row, translation in the last column"
                if np.allclose(M[:3, 3], 0) and np.isclose(M[3, 3], 1) else "")
        raise KneenavError(f"{name} bottom row must be [0, 0, 0, 1]; got {M[3].tolist()}{hint}")
    s = np.linalg.svd(M[:3, :3], compute_uv=False)
    if s[-1] <= 1e-9 * max(s[0], 1e-300):
        raise KneenavError(
            f"{name} is not invertible (its 3 x 3 part is singular, singular values {s.tolist()})"
        )
    return M


def apply(T, points) -> np.ndarray:
    """Map N x 3 points (mm) through a 4 x 4 transform."""
    T = np.asarray(T, dtype=float)
    p = np.asarray(points, dtype=float)
    return p @ T[:3, :3].T + T[:3, 3]


def apply_direction(T, directions) -> np.ndarray:
    """Map direction vectors by the linear part of T and renormalise them to unit length.

    This is how an axis (mechanical, AP) moves under a rigid *or affine* transform.
    """
    d = np.asarray(directions, dtype=float) @ np.asarray(T, dtype=float)[:3, :3].T
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def apply_normal(T, normals) -> np.ndarray:
    """Map plane normals through T with the inverse transpose of its linear part (unit length)."""
    A = np.asarray(T, dtype=float)[:3, :3]
    n = np.asarray(normals, dtype=float) @ np.linalg.inv(A)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def invert(T) -> np.ndarray:
    """Inverse of a 4 x 4 transform (exact for rigid transforms, LU otherwise)."""
    T = as_transform(T)
    A = T[:3, :3]
    if is_rigid(T):
        Ai = A.T
    else:
        Ai = np.linalg.inv(A)
    out = np.eye(4)
    out[:3, :3] = Ai
    out[:3, 3] = -Ai @ T[:3, 3]
    return out


def compose(*Ts) -> np.ndarray:
    """``compose(A, B, C)`` applies C first, then B, then A (matrix product A @ B @ C)."""
    out = np.eye(4)
    for T in Ts:
        out = out @ np.asarray(T, dtype=float)
    return out


def from_rotation_translation(R, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Build a 4 x 4 from a 3 x 3 linear part and a translation (mm)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=float)
    T[:3, 3] = np.asarray(t, dtype=float)
    return T


def rotation_about_axis(axis, angle_deg: float, center=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Rotation by ``angle_deg`` (right-hand rule) about ``axis`` through ``center`` (mm)."""
    a = np.asarray(axis, dtype=float)
    n = np.linalg.norm(a)
    if not np.isfinite(n) or n == 0:
        raise KneenavError("rotation axis must be a finite non-zero vector")
    R = Rotation.from_rotvec(a / n * np.deg2rad(angle_deg)).as_matrix()
    c = np.asarray(center, dtype=float)
    return from_rotation_translation(R, c - R @ c)


def random_unit_vector(rng: np.random.Generator) -> np.ndarray:
    """A direction drawn uniformly on the unit sphere."""
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def perturbation(
    rng: np.random.Generator,
    center,
    rotation_deg: float = 15.0,
    translation_mm: float = 10.0,
) -> np.ndarray:
    """The method's sensitivity perturbation.

    A rotation of ``rotation_deg`` about a uniformly random axis through ``center``
    (the knee centre) followed by a translation of ``translation_mm`` along that axis.
    """
    axis = random_unit_vector(rng)
    T = rotation_about_axis(axis, rotation_deg, center)
    T[:3, 3] += translation_mm * axis
    return T


def is_rigid(T, tol: float = 1e-6) -> bool:
    """True if the linear part is a proper rotation (orthonormal, det +1)."""
    A = np.asarray(T, dtype=float)[:3, :3]
    return bool(np.allclose(A.T @ A, np.eye(3), atol=tol) and np.linalg.det(A) > 0)


def linear_singular_values(T) -> np.ndarray:
    """Singular values of the linear part, largest first: the scales an affine fit applied."""
    return np.linalg.svd(np.asarray(T, dtype=float)[:3, :3], compute_uv=False)


def rotation_angle_deg(T) -> float:
    """Angle (deg) of the rotation part of a rigid transform (of the polar factor if affine)."""
    A = np.asarray(T, dtype=float)[:3, :3]
    U, _, Vt = np.linalg.svd(A)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c)))


def translation_mm(T) -> float:
    """Length (mm) of the translation part."""
    return float(np.linalg.norm(np.asarray(T, dtype=float)[:3, 3]))
