"""Normal distributions transform (NDT): coarse rigid registration of point clouds.

Magnusson's point-to-distribution NDT (M. Magnusson, "The three-dimensional normal-
distributions transform", PhD thesis, Örebro 2009, ch. 6): the model points are binned in
cubic cells; every cell with enough points becomes a Gaussian (mean, covariance). The data
points are scored against the Gaussians of the cells near them with a Gaussian-plus-uniform
(outlier) likelihood, and Newton's method with the analytic gradient and Hessian finds the
rigid pose of best score. Cells go from coarse to fine, so the method pulls in from several
millimetres off without correspondences, where ICP would lock onto the nearest wrong ridge.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ..errors import KneenavError
from ..surface import Surface
from ..transforms import apply, as_points, as_transform
from .horn import check_not_collinear
from .result import RegistrationResult

__all__ = ["ndt", "NDTGrid", "DEFAULT_CELLS_MM", "DEFAULT_OUTLIER_RATIO", "MIN_CELL_POINTS"]

#: coarse-to-fine cell sizes (mm) for fracture surfaces a few centimetres across
DEFAULT_CELLS_MM = (8.0, 4.0, 2.0)
#: expected fraction of data points with no counterpart in the model (PCL's default 0.55)
DEFAULT_OUTLIER_RATIO = 0.55
#: a cell needs this many model points for a covariance
MIN_CELL_POINTS = 6
#: covariance eigenvalues are raised to at least this fraction of the largest one
_EIG_FLOOR = 0.01


class NDTGrid:
    """The model points as Gaussians in cubic cells of ``cell_mm``."""

    def __init__(self, model_points: np.ndarray, cell_mm: float,
                 outlier_ratio: float = DEFAULT_OUTLIER_RATIO) -> None:
        Y = np.asarray(model_points, float)
        key = np.floor(Y / cell_mm).astype(np.int64)
        _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        inv = inv.reshape(-1)
        order = np.argsort(inv, kind="stable")
        starts = np.concatenate([[0], np.cumsum(counts)])
        means, icovs = [], []
        for c in np.flatnonzero(counts >= MIN_CELL_POINTS):
            pts = Y[order[starts[c]:starts[c + 1]]]
            mu = pts.mean(axis=0)
            S = np.cov(pts.T)
            w, V = np.linalg.eigh(S)
            w = np.maximum(w, _EIG_FLOOR * max(w[-1], 1e-12))
            means.append(mu)
            icovs.append((V / w) @ V.T)
        if not means:
            raise KneenavError(
                f"NDT: no {cell_mm:g} mm cell holds {MIN_CELL_POINTS} model points; give more "
                "model points or larger cells"
            )
        self.cell_mm = float(cell_mm)
        self.means = np.array(means)
        self.icovs = np.array(icovs)
        self.tree = cKDTree(self.means)
        # Magnusson eq. 6.8: the Gaussian-plus-uniform score fitted by a Gaussian
        c1 = 10.0 * (1.0 - outlier_ratio)
        c2 = outlier_ratio / cell_mm**3
        d3 = -np.log(c2)
        self.d1 = -np.log(c1 + c2) - d3
        self.d2 = -2.0 * np.log((-np.log(c1 * np.exp(-0.5) + c2) - d3) / self.d1)

    def _pairs(self, X: np.ndarray, k: int = 4):
        d, idx = self.tree.query(X, k=k, distance_upper_bound=self.cell_mm)
        ok = np.isfinite(d)
        pi, ci = np.nonzero(ok)
        return pi, idx[pi, ci]

    def score(self, X: np.ndarray) -> float:
        """Negative NDT score (lower is better) of data points X."""
        pi, ci = self._pairs(X)
        q = X[pi] - self.means[ci]
        m = np.einsum("ni,nij,nj->n", q, self.icovs[ci], q)
        return float(np.sum(self.d1 * np.exp(-0.5 * self.d2 * m)))

    def derivatives(self, X: np.ndarray, c: np.ndarray):
        """Score, gradient and Hessian wrt a small motion (rotation vector about c, shift)."""
        pi, ci = self._pairs(X)
        y = X[pi] - c
        q = X[pi] - self.means[ci]
        A = self.icovs[ci]
        Aq = np.einsum("nij,nj->ni", A, q)
        m = np.einsum("ni,ni->n", q, Aq)
        e = np.exp(-0.5 * self.d2 * m)
        f = float(np.sum(self.d1 * e))
        n = len(pi)
        # dx/dp: rotation columns -[y]x, translation columns I
        J = np.zeros((n, 3, 6))
        J[:, 0, 1], J[:, 0, 2] = y[:, 2], -y[:, 1]
        J[:, 1, 0], J[:, 1, 2] = -y[:, 2], y[:, 0]
        J[:, 2, 0], J[:, 2, 1] = y[:, 1], -y[:, 0]
        J[:, :, 3:] = np.eye(3)
        qAJ = np.einsum("ni,nij->nj", Aq, J)  # n x 6
        w = -self.d1 * self.d2 * e  # > 0
        g = np.einsum("n,nj->j", w, qAJ)
        JAJ = np.einsum("nik,nij,njl->nkl", J, A, J)
        H = np.einsum("n,nkl->kl", w, JAJ - self.d2 * qAJ[:, :, None] * qAJ[:, None, :])
        # second derivatives of the rotated point: 1/2 (e_i y_j + e_j y_i) - delta_ij y
        Hr = 0.5 * (Aq[:, :, None] * y[:, None, :] + Aq[:, None, :] * y[:, :, None])
        Hr -= np.einsum("ni,ni->n", Aq, y)[:, None, None] * np.eye(3)
        H[:3, :3] += np.einsum("n,nkl->kl", w, Hr)
        return f, g, H, n


def _step_pose(delta: np.ndarray, c: np.ndarray) -> np.ndarray:
    R = Rotation.from_rotvec(delta[:3]).as_matrix()
    D = np.eye(4)
    D[:3, :3] = R
    D[:3, 3] = c + delta[3:] - R @ c
    return D


def _newton(grid: NDTGrid, P: np.ndarray, T: np.ndarray, max_iterations: int,
            tol_mm: float) -> tuple[np.ndarray, int]:
    radius = float(np.sqrt(np.mean(np.sum((P - P.mean(0)) ** 2, axis=1)))) or 1.0
    max_step = 0.5 * grid.cell_mm
    it = 0
    while it < max_iterations:
        it += 1
        X = apply(T, P)
        c = X.mean(axis=0)
        f, g, H, n = grid.derivatives(X, c)
        if n < 6:
            break
        w, V = np.linalg.eigh(H)
        # Newton where the score is convex, a scaled gradient step along the other directions
        w = np.where(w > 1e-9 * max(abs(w).max(), 1e-12), w, abs(w) + 1e-3 * abs(w).max())
        delta = -(V / w) @ (V.T @ g)
        move = np.linalg.norm(delta[3:]) + radius * np.linalg.norm(delta[:3])
        if move > max_step:
            delta *= max_step / move
        # backtracking: a Newton step must lower the score
        step = 1.0
        while step > 1e-3:
            T_try = _step_pose(step * delta, c) @ T
            if grid.score(apply(T_try, P)) < f:
                break
            step *= 0.5
        else:
            break
        T = T_try
        if step * move < tol_mm:
            break
    return T, it


def ndt(
    points,
    model,
    init=None,
    *,
    cells_mm: tuple[float, ...] = DEFAULT_CELLS_MM,
    outlier_ratio: float = DEFAULT_OUTLIER_RATIO,
    max_iterations: int = 40,
    tolerance_mm: float = 1e-3,
) -> RegistrationResult:
    """Rigid NDT of data ``points`` (N x 3, mm) to ``model`` (points or a Surface's vertices).

    Returns a :class:`RegistrationResult` (``model="ndt"``) whose ``transform`` carries the
    points onto the model; ``rms`` is the RMS distance to the nearest model point.
    """
    t0 = time.perf_counter()
    P = as_points(points, name="data points", min_count=6)
    Y = model.vertices if isinstance(model, Surface) else as_points(model, name="model points",
                                                                      min_count=6)
    check_not_collinear(P)
    T0 = np.eye(4) if init is None else as_transform(init, name="initial transform")
    cells = tuple(float(c) for c in cells_mm)
    if not cells or min(cells) <= 0:
        raise KneenavError("NDT cells_mm must be positive cell sizes in mm, coarse to fine")
    if not 0.0 < outlier_ratio < 1.0:
        raise KneenavError("outlier_ratio must lie strictly between 0 and 1")
    tree = cKDTree(Y)

    def rms(T):
        d, _ = tree.query(apply(T, P))
        return float(np.sqrt(np.mean(d * d))), d

    history = [rms(T0)[0]]
    T, total = T0, 0
    converged = True
    used = []
    for cell in cells:
        try:
            grid = NDTGrid(Y, cell, outlier_ratio)
        except KneenavError:
            if cell == cells[-1] and not used:
                raise
            continue  # the model is too sparse for this fine level: keep the coarser result
        used.append(cell)
        T, it = _newton(grid, P, T, max_iterations, tolerance_mm)
        total += it
        converged &= it < max_iterations
        history.append(rms(T)[0])
    r, d = rms(T)
    near = int(np.sum(d <= min(used)))
    return RegistrationResult(
        transform=T, rms=r, iterations=total, converged=bool(converged),
        rms_history=tuple(history), model="ndt", n_points=len(P), n_correspondences=near,
        p95_distance_mm=float(np.percentile(d, 95)), max_distance_mm=float(d.max()),
        time_s=time.perf_counter() - t0, init=T0,
    )
