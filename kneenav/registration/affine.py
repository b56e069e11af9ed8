"""The 12-parameter affine least-squares fit, solved by QR decomposition."""

from __future__ import annotations

import numpy as np
from scipy.linalg import qr, solve_triangular

from ..errors import KneenavError
from ..transforms import as_points

__all__ = ["affine_fit", "AffineSolver"]

#: relative size of the smallest pivot of R below which the design is called rank deficient
RANK_TOL = 1e-8


class AffineSolver:
    """QR factorisation of the affine design matrix [P 1], built once for fixed data points.

    In affine ICP the data points never change, only their correspondences do, so the
    factorisation is reused by every iteration: each solve is one (R^-1 Q^T) C product.
    (With trimming or a distance limit the kept points change, and ICP refactors that
    subset each iteration: a 4-column QR, tens of microseconds.)
    """

    def __init__(self, points: np.ndarray, weights: np.ndarray | None = None) -> None:
        P = np.asarray(points, dtype=float)
        n = len(P)
        if n < 4:
            raise KneenavError(
                f"an affine fit needs at least 4 non-coplanar points, got {n}; digitize more"
            )
        self.center = P.mean(axis=0)  # centring conditions R for points far from the origin
        D = np.empty((n, 4))
        D[:, :3] = P - self.center
        D[:, 3] = 1.0
        self.sqrt_w = None
        if weights is not None:
            w = np.asarray(weights, dtype=float).reshape(-1)
            if w.shape != (n,) or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
                raise KneenavError(f"weights must be {n} finite non-negative numbers")
            self.sqrt_w = np.sqrt(w / w.max())
            D *= self.sqrt_w[:, None]
        Q, R, piv = qr(D, mode="economic", pivoting=True)
        d = np.abs(np.diag(R))
        if d[-1] <= RANK_TOL * d[0] * np.sqrt(n):
            raise KneenavError(
                "the points are coplanar (or collinear), so an affine transform is not "
                "determined: the design matrix is rank deficient. Add points off that plane, "
                "e.g. on the anterior and both condylar faces"
            )
        # X[piv] = R^-1 Q^T C: the 4 x n solve matrix, applied by one product per iteration
        self._M = np.empty((4, n))
        self._M[piv] = solve_triangular(R, Q.T)

    def solve(self, targets: np.ndarray) -> np.ndarray:
        """The 4 x 4 affine T minimising sum w |T p - target|^2 for these fixed points."""
        C = np.asarray(targets, dtype=float)
        if self.sqrt_w is not None:
            C = C * self.sqrt_w[:, None]
        X = self._M @ C
        T = np.eye(4)
        T[:3, :3] = X[:3].T
        T[:3, 3] = X[3] - X[:3].T @ self.center
        return T


def affine_fit(source, target, weights=None) -> np.ndarray:
    """Best 12-parameter affine 4 x 4 T minimising sum w |T source - target|^2 (QR least squares).

    Raises KneenavError for fewer than 4 points or coplanar points (rank-deficient design)
    instead of returning an arbitrary solution.
    """
    a = as_points(source, name="source points")
    b = as_points(target, name="target points")
    if a.shape != b.shape:
        raise KneenavError(f"source and target must pair up: shapes {a.shape} and {b.shape}")
    return AffineSolver(a, weights).solve(b)
