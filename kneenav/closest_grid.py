"""Exact closest points from a candidate-triangle grid (numba), built lazily per Surface.

Space around the atlas is cut into cubic cells of side ``s``. A cell with centre c whose
nearest triangle lies at d(c) holds every triangle within d(c) + s*sqrt(3) (the cell's
diagonal) of c: for any point p in the cell, |p - c| <= h (half the diagonal), the nearest
triangle is at most d(c) + h from p, hence at most d(c) + 2h from c, so it is in the list.
A query is then a handful of exact point-triangle tests: the list is sorted by distance
from c, and triangle j cannot beat the best so far once d_j(c) - |p - c| exceeds it.

The answer is the same triangle, distance and closest point as the tree's
(:mod:`kneenav.closest`): the same point-triangle arithmetic and the same total order
(smaller rounded distance, then the lower triangle id) over a set that provably contains
the winner. Cells are built on first visit (one range search of the tree each) and kept
for the Surface's life; cells farther than ``band_mm`` from the surface, and points outside
the grid's box, are answered by the tree, warm-started from the point's last triangle.
"""

from __future__ import annotations

import threading

import numpy as np
from numba import njit

from .closest import Follower, _better, _box_sq, _search, _tri_closest

__all__ = ["CandidateGrid", "CELL_MM", "BAND_MM"]

#: cell side (mm)
CELL_MM = 0.35
#: cells whose centre is farther than this from the surface hold no list (tree instead)
BAND_MM = 8.0
#: a cell is built on its second visit (1) or its first (0): ICP's far-off first
#: iterations visit most cells once per registration, where a build would cost more than
#: the tree's answer
BUILD_AFTER = 1
#: the grid's box reaches this far beyond the surface's bounding box (mm)
PAD_MM = 6.0
_SQRT3 = 3.0 ** 0.5
_HASH = 2654435761
_FAR = -3  # a cell beyond the band: the tree answers
_SEEN = -4  # a cell visited once, not built yet
#: relative and absolute slack (mm) on a cell's list radius, far above rounding
_SLACK_REL = 1e-9
_SLACK_ABS = 1e-9
#: a float64 distance times this, in float32, is below the distance (float32 eps 6e-8)
_ROUND_DOWN = 1.0 - 1e-6
#: the grid stops building cells beyond this many list entries (8 bytes each); the
#: remaining cells are answered by the tree
MAX_ENTRIES = 1 << 24
#: ... or beyond this many hash slots (16 bytes each, at most half of them used)
MAX_SLOTS = 1 << 22


@njit(cache=True, nogil=True)
def _range(cx, cy, cz, r_sq, A, AB, AC, tb, nb, left, start, count, stack, out_k, out_d, n0):
    """Append to out_k/out_d (from n0) every triangle slot within sqrt(r_sq) of c and its
    distance (float32, rounded down); returns the new end (-1 when out_k is too small) and
    the smallest squared distance found."""  # pragma: no cover
    n = n0
    low = np.inf
    cap = out_k.shape[0]
    sp = 1
    stack[0] = 0
    while sp > 0:
        sp -= 1
        node = stack[sp]
        if _box_sq(cx, cy, cz, nb, node) > r_sq:
            continue
        lc = left[node]
        if lc >= 0:
            stack[sp] = start[node]
            stack[sp + 1] = lc
            sp += 2
            continue
        s0 = start[node]
        for k in range(s0, s0 + count[node]):
            if _box_sq(cx, cy, cz, tb, k) > r_sq:
                continue
            qx, qy, qz = _tri_closest(cx, cy, cz, A, AB, AC, k)
            dd = (qx - cx) ** 2 + (qy - cy) ** 2 + (qz - cz) ** 2
            if dd <= r_sq:
                low = min(low, dd)
                if n >= cap:
                    return -1, low
                out_k[n] = k
                # stored in float32 rounded down: a lower bound is all a query needs
                out_d[n] = np.float32(np.sqrt(dd) * _ROUND_DOWN)
                n += 1
    return n, low


@njit(cache=True, nogil=True)
def _build_cell(ix, iy, iz, t_prev, geo, st, cell_start, cell_cnt, pool_k, pool_d,
                A, AB, AC, tb, nb, left, start, count, order, rank, stack, stack_d, lst,
                lst_d):  # pragma: no cover - compiled
    """The list of cell (ix, iy, iz): its id, _FAR beyond the band, or -1 / -2 when the
    list entries / the cell table must grow first (nothing is committed then)."""
    ox, oy, oz, s, band = geo[0], geo[1], geo[2], geo[3], geo[4]
    diag = s * np.sqrt(3.0)
    if st[0] >= cell_start.shape[0]:
        return -2
    cx, cy, cz = ox + (ix + 0.5) * s, oy + (iy + 0.5) * s, oz + (iz + 0.5) * s
    n0 = st[1]
    # the point's last triangle bounds d(c): one range search to that bound plus the
    # diagonal finds the nearest triangle and a superset of the list
    u = np.inf
    if t_prev >= 0:
        qx, qy, qz = _tri_closest(cx, cy, cz, A, AB, AC, rank[t_prev])
        u = np.sqrt((qx - cx) ** 2 + (qy - cy) ** 2 + (qz - cz) ** 2)
    if u <= band:
        r = (u + diag) * (1.0 + _SLACK_REL) + _SLACK_ABS
        n1, b0 = _range(cx, cy, cz, r * r, A, AB, AC, tb, nb, left, start, count, stack,
                        pool_k, pool_d, n0)
        if n1 < 0:
            return -1
        d0 = np.sqrt(b0)
        r = (d0 + diag) * (1.0 + _SLACK_REL) + _SLACK_ABS
        m = n0
        for j in range(n0, n1):  # keep those within d(c) + diagonal
            if pool_d[j] <= r:
                pool_k[m] = pool_k[j]
                pool_d[m] = pool_d[j]
                m += 1
        n1 = m
    else:
        b0, _, _, _, _, _, _ = _search(cx, cy, cz, np.inf, -1, 0.0, 0.0, 0.0, -1.0, A, AB,
                                       AC, tb, nb, left, start, count, order, stack, stack_d,
                                       lst, lst_d, 0)
        d0 = np.sqrt(b0)
        if d0 > band:
            return _FAR
        r = (d0 + diag) * (1.0 + _SLACK_REL) + _SLACK_ABS
        n1, _ = _range(cx, cy, cz, r * r, A, AB, AC, tb, nb, left, start, count, stack,
                       pool_k, pool_d, n0)
        if n1 < 0:
            return -1
    if d0 > band:
        return _FAR
    srt = np.argsort(pool_d[n0:n1], kind="mergesort")
    pool_k[n0:n1] = pool_k[n0:n1][srt]
    pool_d[n0:n1] = pool_d[n0:n1][srt]
    cell = st[0]
    cell_start[cell] = n0
    cell_cnt[cell] = n1 - n0
    st[0] += 1
    st[1] = n1
    return cell


@njit(cache=True, nogil=True)
def _grid_query(P, prev, i0, geo, dims, keys, vals, cell_start, cell_cnt, st, pool_k, pool_d,
                A, AB, AC, tb, nb, left, start, count, order, rank,
                sq_out, tri_out, C_out):  # pragma: no cover - compiled
    """Exact closest triangles of P[i0:], building missing cells on the way.

    geo = (origin x, y, z, cell side, band, visits before a cell is built); dims = (nx, ny,
    nz); st = (cells, list entries used, keys used, points answered by the tree, 1 when no
    more cells may be built). Returns (i, status): status 0 when all points are answered,
    else the point i at which a table must grow (1 list entries, 2 cells, 3 keys)."""
    stack = np.empty(256, np.int64)
    stack_d = np.empty(256)
    lst = np.empty(1, np.int64)
    lst_d = np.empty(1)
    ox, oy, oz, s = geo[0], geo[1], geo[2], geo[3]
    lazy = geo[5] > 0
    nx, ny, nz = dims[0], dims[1], dims[2]
    mask = keys.shape[0] - 1
    ix, iy, iz = 0, 0, 0
    for i in range(i0, P.shape[0]):
        px, py, pz = P[i, 0], P[i, 1], P[i, 2]
        fx, fy, fz = (px - ox) / s, (py - oy) / s, (pz - oz) / s
        cell = _FAR
        if 0.0 <= fx < nx and 0.0 <= fy < ny and 0.0 <= fz < nz:
            ix, iy, iz = int(fx), int(fy), int(fz)
            key = (ix * ny + iy) * nz + iz
            h = (key * _HASH) & mask
            while keys[h] != key and keys[h] != -1:
                h = (h + 1) & mask
            if keys[h] == key:
                cell = vals[h]
                if cell == _SEEN and st[4] == 0:  # second visit: build it now
                    cell = _build_cell(ix, iy, iz, prev[i], geo, st, cell_start, cell_cnt,
                                       pool_k, pool_d, A, AB, AC, tb, nb, left, start, count,
                                       order, rank, stack, stack_d, lst, lst_d)
                    if cell < 0 and cell != _FAR:
                        return i, -cell
                    vals[h] = cell
            elif st[4] == 0:
                if 2 * (st[2] + 1) > keys.shape[0]:
                    return i, 3
                if lazy:  # first visit: the tree answers, the cell is built if seen again
                    cell = _SEEN
                else:
                    cell = _build_cell(ix, iy, iz, prev[i], geo, st, cell_start, cell_cnt,
                                       pool_k, pool_d, A, AB, AC, tb, nb, left, start, count,
                                       order, rank, stack, stack_d, lst, lst_d)
                    if cell < 0 and cell != _FAR:
                        return i, -cell
                keys[h] = key
                vals[h] = cell
                st[2] += 1
        best, bt, bx, by, bz = np.inf, -1, 0.0, 0.0, 0.0
        if cell >= 0:
            cx, cy, cz = ox + (ix + 0.5) * s, oy + (iy + 0.5) * s, oz + (iz + 0.5) * s
            delta = np.sqrt((px - cx) ** 2 + (py - cy) ** 2 + (pz - cz) ** 2)
            a = cell_start[cell]
            for j in range(a, a + cell_cnt[cell]):
                if bt >= 0:
                    lb = pool_d[j] - delta
                    if lb > 0.0 and lb * lb > best * (1.0 + 1e-9) + 1e-18:
                        break
                k = pool_k[j]
                qx, qy, qz = _tri_closest(px, py, pz, A, AB, AC, k)
                dd = (qx - px) ** 2 + (qy - py) ** 2 + (qz - pz) ** 2
                t = order[k]
                if _better(dd, t, best, bt):
                    best, bt, bx, by, bz = dd, t, qx, qy, qz
        else:
            st[3] += 1
            if prev[i] >= 0:
                k0 = rank[prev[i]]
                bx, by, bz = _tri_closest(px, py, pz, A, AB, AC, k0)
                best, bt = (bx - px) ** 2 + (by - py) ** 2 + (bz - pz) ** 2, prev[i]
            best, bt, bx, by, bz, _, _ = _search(px, py, pz, best, bt, bx, by, bz, -1.0, A,
                                                 AB, AC, tb, nb, left, start, count, order,
                                                 stack, stack_d, lst, lst_d, 0)
        prev[i] = bt
        sq_out[i] = best
        tri_out[i] = bt
        C_out[i, 0], C_out[i, 1], C_out[i, 2] = bx, by, bz
    return P.shape[0], 0


@njit(cache=True, nogil=True)
def _rehash(keys, vals, new_keys, new_vals):  # pragma: no cover - compiled
    mask = new_keys.shape[0] - 1
    for h in range(keys.shape[0]):
        key = keys[h]
        if key < 0:
            continue
        g = (key * _HASH) & mask
        while new_keys[g] != -1:
            g = (g + 1) & mask
        new_keys[g] = key
        new_vals[g] = vals[h]


class CandidateGrid:
    """The lazily built candidate grid of one :class:`~kneenav.closest.TriangleTree`.

    Thread-safe (one query at a time per grid); its tables only grow."""

    def __init__(self, tree, cell_mm: float | None = None, band_mm: float | None = None,
                 pad_mm: float = PAD_MM, build_after: int | None = None) -> None:
        cell_mm = CELL_MM if cell_mm is None else float(cell_mm)
        band_mm = BAND_MM if band_mm is None else float(band_mm)
        build_after = BUILD_AFTER if build_after is None else int(build_after)
        lo = tree.nb[0, :3] - pad_mm
        hi = tree.nb[0, 3:] + pad_mm
        self.tree = tree
        self.dims = np.maximum(np.ceil((hi - lo) / cell_mm), 1).astype(np.int64)
        self.geo = np.array([*lo, float(cell_mm), float(band_mm), float(build_after)])
        self.keys = np.full(1 << 14, -1, np.int64)
        self.vals = np.zeros(1 << 14, np.int64)
        self.cell_start = np.zeros(1 << 12, np.int64)
        self.cell_cnt = np.zeros(1 << 12, np.int32)
        self.pool_k = np.zeros(1 << 16, np.int32)
        self.pool_d = np.zeros(1 << 16, np.float32)
        #: cells built, list entries used, cells visited (listed or far), tree answers, full
        self.st = np.zeros(5, np.int64)
        self._lock = threading.Lock()

    @property
    def n_cells(self) -> int:
        """Cells holding a candidate list."""
        return int(self.st[0])

    @property
    def nbytes(self) -> int:
        """Memory held by the grid's tables (bytes)."""
        return sum(a.nbytes for a in (self.keys, self.vals, self.cell_start, self.cell_cnt,
                                      self.pool_k, self.pool_d))

    def query(self, P: np.ndarray, prev: np.ndarray, sq: np.ndarray, tri: np.ndarray,
              C: np.ndarray) -> None:
        """Fill sq, tri, C for the N x 3 float64 points P; ``prev`` (per point the last
        triangle id or -1) bounds tree searches and is updated."""
        t = self.tree
        with self._lock:
            i = 0
            while True:
                i, status = _grid_query(P, prev, i, self.geo, self.dims, self.keys, self.vals,
                                        self.cell_start, self.cell_cnt, self.st, self.pool_k,
                                        self.pool_d, *t._arrays(), sq, tri, C)
                if status == 0:
                    return
                self._grow(status)

    def _grow(self, status: int) -> None:
        if status == 1:
            if len(self.pool_k) >= MAX_ENTRIES:
                self.st[4] = 1
                return
            self.pool_k = np.concatenate([self.pool_k, np.zeros_like(self.pool_k)])
            self.pool_d = np.concatenate([self.pool_d, np.zeros_like(self.pool_d)])
        elif status == 2:
            self.cell_start = np.concatenate([self.cell_start, np.zeros_like(self.cell_start)])
            self.cell_cnt = np.concatenate([self.cell_cnt, np.zeros_like(self.cell_cnt)])
        elif status == 3:
            if len(self.keys) >= MAX_SLOTS:
                self.st[4] = 1
                return
            keys = np.full(2 * len(self.keys), -1, np.int64)
            vals = np.zeros(2 * len(self.vals), np.int64)
            _rehash(self.keys, self.vals, keys, vals)
            self.keys, self.vals = keys, vals


class GridTracker(Follower):
    """Exact closest points of the same n points as they move (one ICP run), answered by
    the tree's :class:`CandidateGrid`: the interface of :class:`kneenav.closest.Tracker`,
    the same answers; ``fallbacks`` counts the queries answered by the tree (outside the
    grid's box or band)."""

    kind = "grid"

    def __init__(self, tree, n: int) -> None:
        super().__init__(tree, n)
        self.grid = tree.grid

    def _answer(self, P, sq, tri, C) -> int:
        before = int(self.grid.st[3])
        self.grid.query(P, self.prev, sq, tri, C)
        return int(self.grid.st[3]) - before
