"""Exact point-to-triangle closest points: a compiled bounding-volume tree (numba).

ICP asks the same question every iteration: for each digitized point, the exact closest
point on the atlas (on a triangle's face, edge or corner, never the nearest vertex). This
module answers it with a bounding-box tree over the triangles built once per Surface, and
a *warm start*: the triangle a point was closest to in the previous iteration gives, at the
point's new position, an exact upper bound on its new distance (the distance to that same
triangle), so the tree search prunes every box farther than that from the first node on.
The bound is a true distance whatever the point moved by, so the answer stays exact for
any motion; a good previous triangle only makes it faster. A :class:`Tracker` goes further
for points that move little: it keeps, per point, every triangle within a reach of it and
answers from that list while the move provably cannot bring another triangle nearer.

Where a closest point lies on an edge or corner shared by several triangles, all are at
(nearly) the same distance and the choice only decides which face normal ICP's
point-to-plane step sees. The kernels give a tie to the smaller rounded distance, then the
lower triangle id (a total order: the answer does not depend on the search order or the warm
start); by default those points (about 1-10%) are then settled by libigl's AABB tree, the
engine kneenav used before, so registrations are identical to its results
(``TriangleTree.break_ties``). That costs ~1 ms per query, so where only distances are
needed, or in the basin check's restarts, the kernel's choice is kept (``ties=False``,
:meth:`kneenav.surface.Surface.kernel_ties`): libigl's choice moves the converged pose along
the flat bottom of the RMS valley by up to 0.05 deg against the kernel's (issue 12).

:mod:`kneenav.closest_grid` answers the same queries from a lazily built candidate-triangle
grid (``TRACKER_KIND = "grid"``), bit for bit the same (the 300-trial check: every TRE
identical). Measured (issue 12, CPU time, rigid, N = 1000): with its cells built the query
kernel costs 18 ms per registration against the lists' 48, but a registration from a new
start meets mostly unbuilt cells, and building them costs more than they save (kernel 56 and
90 ms on the first two passes over 15 new problems), so the lists stay the default.

Kernels are compiled with ``cache=True`` (first use in a fresh install compiles them, about
a few seconds, later processes load the cache). ``benchmarks/bench_registration.py``
compares this engine with libigl's AABB tree in the same process.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["TriangleTree", "Tracker", "MARGIN_MM", "CAPACITY"]

LEAF_SIZE = 8
#: smallest extra reach (mm) of a point's triangle list beyond its closest distance
MARGIN_MM = 0.25
#: points moving more than a third of this per query (mm) are searched without a list
MAX_MARGIN_MM = 1.0
#: a point's list reaches this multiple of its last move beyond its closest distance
MARGIN_FACTOR = 3.0
#: triangles listed per point at most
CAPACITY = 24
#: how ICP's trackers answer (TriangleTree.tracker): "grid" (the candidate grid,
#: kneenav.closest_grid) or "list" (per-point lists, :class:`Tracker`); the same answers
TRACKER_KIND = "list"


@njit(cache=True, nogil=True)
def _build(lo, hi, cen, leaf_size):  # pragma: no cover - compiled
    """Median-split tree over triangle boxes; returns node boxes, links and triangle order."""
    n = lo.shape[0]
    cap = 2 * n + 1
    nlo = np.empty((cap, 3))
    nhi = np.empty((cap, 3))
    left = np.full(cap, -1, np.int64)  # child index, or -1 for a leaf
    start = np.zeros(cap, np.int64)  # leaf: first slot in order; inner: right child
    count = np.zeros(cap, np.int64)
    order = np.arange(n)
    stack_node = np.empty(cap, np.int64)
    stack_a = np.empty(cap, np.int64)
    stack_b = np.empty(cap, np.int64)
    nodes = 1
    sp = 0
    stack_node[0], stack_a[0], stack_b[0] = 0, 0, n
    sp = 1
    while sp > 0:
        sp -= 1
        node, a, b = stack_node[sp], stack_a[sp], stack_b[sp]
        cmin = np.full(3, np.inf)
        cmax = np.full(3, -np.inf)
        for j in range(3):
            nlo[node, j] = np.inf
            nhi[node, j] = -np.inf
        for i in range(a, b):
            t = order[i]
            for j in range(3):
                nlo[node, j] = min(nlo[node, j], lo[t, j])
                nhi[node, j] = max(nhi[node, j], hi[t, j])
                cmin[j] = min(cmin[j], cen[t, j])
                cmax[j] = max(cmax[j], cen[t, j])
        if b - a <= leaf_size:
            start[node], count[node] = a, b - a
            continue
        axis = 0
        for j in range(1, 3):
            if cmax[j] - cmin[j] > cmax[axis] - cmin[axis]:
                axis = j
        seg = order[a:b]
        srt = np.argsort(cen[seg, axis], kind="mergesort")
        order[a:b] = seg[srt]
        m = (a + b) // 2
        lc, rc = nodes, nodes + 1
        nodes += 2
        left[node], start[node] = lc, rc
        stack_node[sp], stack_a[sp], stack_b[sp] = rc, m, b
        sp += 1
        stack_node[sp], stack_a[sp], stack_b[sp] = lc, a, m
        sp += 1
    return nlo[:nodes].copy(), nhi[:nodes].copy(), left[:nodes].copy(), \
        start[:nodes].copy(), count[:nodes].copy(), order


@njit(cache=True, nogil=True, inline="always")
def _tri_closest(px, py, pz, A, AB, AC, t):  # pragma: no cover - compiled
    """Closest point on triangle t to p (Ericson, Real-Time Collision Detection 5.1.5)."""
    ax, ay, az = A[t, 0], A[t, 1], A[t, 2]
    abx, aby, abz = AB[t, 0], AB[t, 1], AB[t, 2]
    acx, acy, acz = AC[t, 0], AC[t, 1], AC[t, 2]
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return ax, ay, az
    bpx, bpy, bpz = apx - abx, apy - aby, apz - abz
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return ax + abx, ay + aby, az + abz
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        return ax + v * abx, ay + v * aby, az + v * abz
    cpx, cpy, cpz = apx - acx, apy - acy, apz - acz
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return ax + acx, ay + acy, az + acz
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        return ax + w * acx, ay + w * acy, az + w * acz
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return (ax + abx + w * (acx - abx), ay + aby + w * (acy - aby),
                az + abz + w * (acz - abz))
    s = va + vb + vc
    if s == 0.0:  # degenerate sliver that reached this branch: its longest edge
        return ax, ay, az
    v = vb / s
    w = vc / s
    return ax + v * abx + w * acx, ay + v * aby + w * acy, az + v * abz + w * acz


@njit(cache=True, nogil=True, inline="always")
def _box_sq(px, py, pz, nb, node):  # pragma: no cover - compiled
    """Squared distance from p to the node's box (0 inside)."""
    dx = max(nb[node, 0] - px, 0.0, px - nb[node, 3])
    dy = max(nb[node, 1] - py, 0.0, py - nb[node, 4])
    dz = max(nb[node, 2] - pz, 0.0, pz - nb[node, 5])
    return dx * dx + dy * dy + dz * dz


@njit(cache=True, nogil=True, inline="always")
def _better(dd, t, best, bt):  # pragma: no cover - compiled
    """dd at triangle t beats best at bt: nearer as computed (the rounded squared distance),
    or exactly as near with a lower id: a total order, so the answer does not depend on the
    search order."""
    if bt < 0:
        return True
    return dd < best or (dd == best and t < bt)


@njit(cache=True, nogil=True)
def _search(px, py, pz, best, bt, bx, by, bz, radius_sq, A, AB, AC, tb, nb, left, start, count,
            order, stack, stack_d, lst, lst_d, cnt_max):  # pragma: no cover - compiled
    """Nearest triangle to p, starting from the bound ``best`` (at triangle bt).

    With ``radius_sq`` >= 0 also lists (in ``lst``, at most ``cnt_max``) every triangle
    within that squared radius and returns the radius below which the list is complete.
    """
    n_list = 0
    complete_sq = radius_sq
    sp = 1
    stack[0] = 0
    stack_d[0] = 0.0
    while sp > 0:
        sp -= 1
        node = stack[sp]
        lim = best if best > radius_sq else radius_sq
        if stack_d[sp] > lim:
            continue
        lc = left[node]
        if lc < 0:
            s0 = start[node]
            for k in range(s0, s0 + count[node]):
                if _box_sq(px, py, pz, tb, k) > lim:
                    continue
                cx, cy, cz = _tri_closest(px, py, pz, A, AB, AC, k)
                dd = (cx - px) ** 2 + (cy - py) ** 2 + (cz - pz) ** 2
                t = order[k]
                if _better(dd, t, best, bt):
                    best, bt, bx, by, bz = dd, t, cx, cy, cz
                if dd <= radius_sq and cnt_max > 0:
                    # keep the cnt_max nearest, sorted by distance; the nearest dropped
                    # one bounds the radius within which the list is complete
                    if n_list == cnt_max:
                        if dd >= lst_d[n_list - 1]:
                            complete_sq = min(complete_sq, dd)
                            continue
                        complete_sq = min(complete_sq, lst_d[n_list - 1])
                        n_list -= 1
                    j = n_list
                    while j > 0 and lst_d[j - 1] > dd:
                        lst[j] = lst[j - 1]
                        lst_d[j] = lst_d[j - 1]
                        j -= 1
                    lst[j] = k
                    lst_d[j] = dd
                    n_list += 1
            continue
        rc = start[node]
        dl = _box_sq(px, py, pz, nb, lc)
        dr = _box_sq(px, py, pz, nb, rc)
        lim = best if best > radius_sq else radius_sq
        if dl <= dr:
            if dr <= lim:
                stack[sp], stack_d[sp] = rc, dr
                sp += 1
            if dl <= lim:
                stack[sp], stack_d[sp] = lc, dl
                sp += 1
        else:
            if dl <= lim:
                stack[sp], stack_d[sp] = lc, dl
                sp += 1
            if dr <= lim:
                stack[sp], stack_d[sp] = rc, dr
                sp += 1
    return best, bt, bx, by, bz, n_list, complete_sq


@njit(cache=True, nogil=True)
def _query(P, warm, A, AB, AC, tb, nb, left, start, count, order, rank,
           sq_out, tri_out, C_out):  # pragma: no cover - compiled
    stack = np.empty(256, np.int64)
    stack_d = np.empty(256)
    lst = np.empty(1, np.int64)
    lst_d = np.empty(1)
    for i in range(P.shape[0]):
        px, py, pz = P[i, 0], P[i, 1], P[i, 2]
        best, bt, bx, by, bz = np.inf, -1, 0.0, 0.0, 0.0
        t0 = warm[i]
        if t0 >= 0:
            k0 = rank[t0]
            bx, by, bz = _tri_closest(px, py, pz, A, AB, AC, k0)
            best, bt = (bx - px) ** 2 + (by - py) ** 2 + (bz - pz) ** 2, t0
        best, bt, bx, by, bz, _, _ = _search(px, py, pz, best, bt, bx, by, bz, -1.0, A, AB,
                                             AC, tb, nb, left, start, count, order, stack,
                                             stack_d, lst, lst_d, 0)
        sq_out[i] = best
        tri_out[i] = bt
        C_out[i, 0], C_out[i, 1], C_out[i, 2] = bx, by, bz


@njit(cache=True, nogil=True)
def _track(P, p0, reach, lists, lists_d, n_in, prev, margin_min, factor, margin_max,
           A, AB, AC, tb, nb, left, start, count, order, rank,
           sq_out, tri_out, C_out):  # pragma: no cover - compiled
    """Warm-started exact query. Per point i the state is a position p0[i], a list of every
    triangle within reach[i] of it (n_in[i] entries; -1: no list) and its last triangle.

    At a new position p, |p - p0| = delta: the nearest listed triangle, at distance b, is
    the exact answer when b + delta < reach (any unlisted triangle is at least reach from
    p0, so at least reach - delta > b from p). Otherwise the tree is searched, bounded by
    the last triangle's distance at p, and the list rebuilt around p with a reach of that
    distance plus a margin of twice the move (at least ``margin_min``)."""
    stack = np.empty(256, np.int64)
    stack_d = np.empty(256)
    K = lists.shape[1]
    n_fallback = 0
    for i in range(P.shape[0]):
        px, py, pz = P[i, 0], P[i, 1], P[i, 2]
        best, bt, bx, by, bz = np.inf, -1, 0.0, 0.0, 0.0
        delta = np.sqrt((px - p0[i, 0]) ** 2 + (py - p0[i, 1]) ** 2 + (pz - p0[i, 2]) ** 2)
        if n_in[i] >= 0 and delta < reach[i]:
            for j in range(n_in[i]):
                # listed by distance from p0: the rest are at least lists_d - delta from p
                if bt >= 0:
                    lb = np.sqrt(lists_d[i, j]) - delta
                    if lb > 0.0 and lb * lb > best * (1.0 + 1e-9) + 1e-18:
                        break
                k = lists[i, j]
                cx, cy, cz = _tri_closest(px, py, pz, A, AB, AC, k)
                dd = (cx - px) ** 2 + (cy - py) ** 2 + (cz - pz) ** 2
                t = order[k]
                if _better(dd, t, best, bt):
                    best, bt, bx, by, bz = dd, t, cx, cy, cz
            if bt >= 0 and (np.sqrt(best) + delta) * (1.0 + 1e-12) + 1e-12 < reach[i]:
                sq_out[i] = best
                tri_out[i] = bt
                C_out[i, 0], C_out[i, 1], C_out[i, 2] = bx, by, bz
                continue
        n_fallback += 1
        if bt < 0 and prev[i] >= 0:
            k0 = rank[prev[i]]
            bx, by, bz = _tri_closest(px, py, pz, A, AB, AC, k0)
            best, bt = (bx - px) ** 2 + (by - py) ** 2 + (bz - pz) ** 2, prev[i]
        # list only points that move little (a list reaching far costs more than it saves)
        margin = max(margin_min, factor * delta) if prev[i] >= 0 else margin_max
        r = np.sqrt(best) + margin if bt >= 0 and margin <= margin_max else -1.0
        best, bt, bx, by, bz, n, complete_sq = _search(
            px, py, pz, best, bt, bx, by, bz, r * r if r > 0 else -1.0, A, AB, AC, tb, nb, left,
            start, count, order, stack, stack_d, lists[i], lists_d[i], K)
        if r > 0:
            n_in[i] = n
            reach[i] = np.sqrt(complete_sq)
        else:
            n_in[i] = -1
        p0[i, 0], p0[i, 1], p0[i, 2] = px, py, pz
        prev[i] = bt
        sq_out[i] = best
        tri_out[i] = bt
        C_out[i, 0], C_out[i, 1], C_out[i, 2] = bx, by, bz
    return n_fallback


@njit(cache=True, nogil=True)
def _on_boundary(C, tri, rank, A, AB, AC, tol):  # pragma: no cover - compiled
    """True where the closest point lies on (within ``tol`` barycentric of) an edge or a
    corner of its triangle: there the neighbouring triangles are as near (a tie)."""
    out = np.zeros(C.shape[0], np.bool_)
    for i in range(C.shape[0]):
        k = rank[tri[i]]
        qx, qy, qz = C[i, 0] - A[k, 0], C[i, 1] - A[k, 1], C[i, 2] - A[k, 2]
        d00 = AB[k, 0] ** 2 + AB[k, 1] ** 2 + AB[k, 2] ** 2
        d11 = AC[k, 0] ** 2 + AC[k, 1] ** 2 + AC[k, 2] ** 2
        d01 = AB[k, 0] * AC[k, 0] + AB[k, 1] * AC[k, 1] + AB[k, 2] * AC[k, 2]
        d20 = qx * AB[k, 0] + qy * AB[k, 1] + qz * AB[k, 2]
        d21 = qx * AC[k, 0] + qy * AC[k, 1] + qz * AC[k, 2]
        den = d00 * d11 - d01 * d01
        if den <= 0.0:
            out[i] = True
            continue
        v = (d11 * d20 - d01 * d21) / den
        w = (d00 * d21 - d01 * d20) / den
        out[i] = min(v, w, 1.0 - v - w) <= tol
    return out


#: barycentric margin within which a closest point counts as on an edge or corner
BOUNDARY_TOL = 1e-9
#: ties farther than this from the surface keep the compiled engine's triangle (their distance
#: and closest point are exact either way): a stray point hundreds of mm away almost always
#: ties at a vertex, and libigl's tree answers such points ~6x slower than near ones
TIE_PARITY_MM = 20.0


class TriangleTree:
    """The compiled tree of one triangle mesh (float64, C-contiguous arrays).

    Triangles are stored in tree order (a leaf's triangles are adjacent in memory);
    ``order[k]`` is the mesh's triangle id of slot k and ``rank`` its inverse.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, leaf_size: int = LEAF_SIZE
                 ) -> None:
        V = np.ascontiguousarray(vertices, dtype=np.float64)
        F = np.ascontiguousarray(faces, dtype=np.int64)
        tri = V[F]
        lo, hi = tri.min(axis=1), tri.max(axis=1)
        nlo, nhi, self.left, self.start, self.count, self.order = _build(
            lo, hi, np.ascontiguousarray(tri.mean(axis=1)), int(leaf_size))
        self.nb = np.ascontiguousarray(np.hstack([nlo, nhi]))
        self.rank = np.empty_like(self.order)
        self.rank[self.order] = np.arange(len(self.order))
        t = tri[self.order]
        self.A = np.ascontiguousarray(t[:, 0])
        self.AB = np.ascontiguousarray(t[:, 1] - t[:, 0])
        self.AC = np.ascontiguousarray(t[:, 2] - t[:, 0])
        self.tb = np.ascontiguousarray(np.hstack([t.min(axis=1), t.max(axis=1)]))
        self.n_triangles = len(F)
        self.V, self.F = V, F
        self._igl = None
        self._grid = None

    def break_ties(self, P, sq, tri, C) -> int:
        """Where the closest point lies on a shared edge or corner, several triangles are
        equally near; take libigl's AABB answer there (the engine kneenav used before), so
        the triangle, hence the normal ICP's point-to-plane step uses, is the one it chose
        (for points within ``TIE_PARITY_MM``). Modifies the arrays in place; returns how many
        points libigl settled."""
        idx = np.flatnonzero(_on_boundary(C, tri, self.rank, self.A, self.AB, self.AC,
                                          BOUNDARY_TOL))
        idx = idx[sq[idx] <= TIE_PARITY_MM ** 2]
        if len(idx):
            if self._igl is None:
                import igl

                self._igl = igl.AABB()
                self._igl.init(self.V, self.F)
            s2, t2, c2 = self._igl.squared_distance(self.V, self.F,
                                                    np.ascontiguousarray(P[idx]))
            sq[idx] = np.asarray(s2).reshape(-1)
            tri[idx] = np.asarray(t2).reshape(-1)
            C[idx] = np.asarray(c2).reshape(-1, 3)
        return len(idx)

    def _arrays(self):
        return (self.A, self.AB, self.AC, self.tb, self.nb, self.left, self.start, self.count,
                self.order, self.rank)

    def query(self, P: np.ndarray, warm: np.ndarray | None = None, ties: bool = True
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(squared distances, triangle ids, closest points) for N x 3 float64 points.

        ``warm``: per point a triangle id whose distance starts the search as its bound
        (e.g. last iteration's), -1 for none; the answer is exact either way. ``ties``:
        settle ties as libigl does (:meth:`break_ties`); False keeps the kernel's choice
        (same distances and points, only the triangle of a tie may differ).
        """
        P = np.ascontiguousarray(P, dtype=np.float64)
        n = len(P)
        if warm is None:
            warm = np.full(n, -1, np.int64)
        else:
            warm = np.ascontiguousarray(warm, dtype=np.int64)
            if warm.shape != (n,):
                raise ValueError("warm must hold one triangle id per point")
            if n and (warm.max() >= self.n_triangles or warm.min() < -1):
                raise ValueError("warm triangle ids out of range")
        sq, tri, C = np.empty(n), np.empty(n, np.int64), np.empty((n, 3))
        _query(P, warm, *self._arrays(), sq, tri, C)
        if ties:
            self.break_ties(P, sq, tri, C)
        return sq, tri, C

    @property
    def grid(self):
        """The lazily built :class:`~kneenav.closest_grid.CandidateGrid` of this tree."""
        if self._grid is None:
            from .closest_grid import CandidateGrid

            self._grid = CandidateGrid(self)
        return self._grid

    def tracker(self, n: int, kind: str | None = None):
        """A warm-start state for n points that move between queries (one ICP run):
        ``"grid"`` answers from the candidate grid
        (:class:`~kneenav.closest_grid.GridTracker`), ``"list"`` from per-point triangle
        lists (:class:`Tracker`); both give the tree's exact answers. None:
        :data:`TRACKER_KIND`."""
        kind = TRACKER_KIND if kind is None else kind
        if kind == "grid":
            from .closest_grid import GridTracker

            return GridTracker(self, n)
        if kind == "list":
            return Tracker(self, n, MARGIN_MM, CAPACITY)
        raise ValueError(f"tracker kind must be 'grid' or 'list', got {kind!r}")


class Follower:
    """What every tracker shares: the same n points followed through one ICP run, their
    previous triangles, counters, and libigl's tie settling; a subclass answers the
    queries (``_answer``: fills sq, tri, C and returns how many fell back to the tree)."""

    kind = "?"

    def __init__(self, tree: TriangleTree, n: int) -> None:
        self.tree = tree
        self.n = int(n)
        self.prev = np.full(self.n, -1, np.int64)
        #: how many point queries fell back to the tree (the rest: answered by the tracker)
        self.fallbacks = 0
        self.queries = 0
        #: how many point queries were ties settled by libigl (see TriangleTree.break_ties)
        self.ties = 0
        #: settle ties as libigl does (set per ICP run by Surface.tracker)
        self.libigl_ties = True

    def _answer(self, P, sq, tri, C) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def query(self, P: np.ndarray, ties: bool | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(squared distances, triangle ids, closest points) of the n points at P; ``ties``
        as for :meth:`TriangleTree.query` (None: ``libigl_ties``)."""
        P = np.ascontiguousarray(P, dtype=np.float64)
        if P.shape != (self.n, 3):
            raise ValueError(f"the tracker follows {self.n} points, got an array {P.shape}")
        sq, tri, C = np.empty(self.n), np.empty(self.n, np.int64), np.empty((self.n, 3))
        self.fallbacks += self._answer(P, sq, tri, C)
        if self.libigl_ties if ties is None else ties:
            self.ties += self.tree.break_ties(P, sq, tri, C)
        self.queries += self.n
        return sq, tri, C


class Tracker(Follower):
    """Exact closest points for the same n points as they move (see ``_track``)."""

    kind = "list"

    def __init__(self, tree: TriangleTree, n: int, margin_mm: float, capacity: int) -> None:
        super().__init__(tree, n)
        self.margin = float(margin_mm)
        self.factor = MARGIN_FACTOR
        self.margin_max = MAX_MARGIN_MM
        self.p0 = np.zeros((self.n, 3))
        self.reach = np.zeros(self.n)
        self.lists = np.zeros((self.n, int(capacity)), np.int64)
        self.lists_d = np.zeros((self.n, int(capacity)))
        self.n_in = np.full(self.n, -1, np.int64)

    def _answer(self, P, sq, tri, C) -> int:
        return _track(P, self.p0, self.reach, self.lists, self.lists_d, self.n_in, self.prev,
                      self.margin, self.factor, self.margin_max, *self.tree._arrays(), sq, tri,
                      C)
