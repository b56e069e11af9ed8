"""Horn's closed-form absolute orientation with unit quaternions (J Opt Soc Am A 4:629, 1987)."""

from __future__ import annotations

import numpy as np

from ..errors import KneenavError
from ..transforms import as_points

__all__ = ["horn"]


def _weights(weights, n: int) -> np.ndarray:
    if weights is None:
        return np.full(n, 1.0 / n)
    w = np.asarray(weights, dtype=float).reshape(-1)
    if w.shape != (n,) or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
        raise KneenavError(f"weights must be {n} finite non-negative numbers with a positive sum")
    return w / w.sum()


def horn(source, target, weights=None, scale: bool = False) -> np.ndarray:
    """Best rigid (optionally similarity) 4 x 4 T minimising sum w |T source - target|^2.

    The rotation is the eigenvector of the largest eigenvalue of Horn's symmetric 4 x 4
    matrix, so it is always a proper rotation (det +1), never a reflection. With
    ``scale=True`` an isotropic scale is fitted too (the least-squares scale for the
    target, s = sum w b'.(R a') / sum w |a'|^2). Needs >= 3 non-collinear source points.
    """
    a = as_points(source, name="source points", min_count=3)
    b = as_points(target, name="target points", min_count=3)
    if a.shape != b.shape:
        raise KneenavError(f"source and target must pair up: shapes {a.shape} and {b.shape}")
    w = _weights(weights, len(a))
    check_not_collinear(a, w)
    return _horn_unchecked(a, b, w, scale)


def check_not_collinear(a: np.ndarray, w: np.ndarray | None = None) -> None:
    """Raise KneenavError when the points lie on one line (rotation about it undetermined)."""
    w = np.full(len(a), 1.0 / len(a)) if w is None else w
    A = a - w @ a
    sv = np.linalg.svd(A * np.sqrt(w)[:, None], compute_uv=False)
    if sv[1] <= 1e-9 * max(sv[0], 1e-300):
        raise KneenavError(
            "the points are collinear (or coincide), so a rotation about their line is "
            "undetermined; digitize points spread over the surface"
        )


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z) (Horn 1987, eq. 4)."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (y * x + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (z * x - w * y), 2 * (z * y + w * x), w * w - x * x - y * y + z * z],
        ]
    )


def _horn_unchecked(a: np.ndarray, b: np.ndarray, w: np.ndarray, scale: bool = False):
    """Horn's solution without input checks (ICP's inner loop checks once, up front)."""
    ca = w @ a
    cb = w @ b
    A = a - ca
    B = b - cb
    S = (A * w[:, None]).T @ B  # S[i, j] = sum w a_i b_j
    Sxx, Sxy, Sxz = S[0]
    Syx, Syy, Syz = S[1]
    Szx, Szy, Szz = S[2]
    N = np.array(
        [
            [Sxx + Syy + Szz, Syz - Szy, Szx - Sxz, Sxy - Syx],
            [Syz - Szy, Sxx - Syy - Szz, Sxy + Syx, Szx + Sxz],
            [Szx - Sxz, Sxy + Syx, -Sxx + Syy - Szz, Syz + Szy],
            [Sxy - Syx, Szx + Sxz, Syz + Szy, -Sxx - Syy + Szz],
        ]
    )
    _, vecs = np.linalg.eigh(N)
    R = _quat_to_matrix(vecs[:, -1])  # eigenvalues ascending: the last is the largest
    s = 1.0
    if scale:
        s = float(np.sum(w * np.einsum("ij,ij->i", B, A @ R.T)) / np.sum(w * (A * A).sum(1)))
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = cb - s * R @ ca
    return T
