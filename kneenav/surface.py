"""The atlas surface: a triangle mesh with an exact closest-point index built once.

Closest-point queries are ICP's inner loop. kneenav answers them *exactly* (the true
closest point on the triangle, not the nearest vertex), built on the first query and reused
by every later one, with one of two engines (:func:`closest_engine`):

- ``"numba"`` (``pip install kneenav[fast]``): a compiled bounding-box tree
  (:mod:`kneenav.closest`); ICP follows its points with a warm-started
  :class:`~kneenav.closest.Tracker`. About 1.4x faster per registration once loaded, but
  loading numba's compiled cache costs ~1-2 s per process (a one-shot command is slower);
- ``"libigl"`` (always there): libigl's AABB tree, no warm start.

Both are exact to rounding (1e-9 mm, tested); at convergence a rounding-level difference can
flip ICP's last accept/stop decision, so TREs may differ by up to ~0.03 deg between engines,
as they do for the same engine when the atlas moves by 1e-9 mm. ``KNEENAV_CLOSEST=libigl``
forces the always-available engine. ``benchmarks/bench_registration.py`` compares them with
trimesh's proximity query and a nearest-vertex KD-tree.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import sys
import threading
from dataclasses import dataclass

import igl
import numpy as np
import trimesh

from .errors import KneenavError
from .transforms import as_points

__all__ = ["Surface", "ClosestPoints", "collision_object", "kernel_ties", "MIN_EXTENT_MM",
           "MAX_COORDINATE_MM", "robust_extent_mm", "closest_engine", "CLOSEST_ENGINES"]

#: exact closest-point engines, fastest first (see the module docstring)
CLOSEST_ENGINES = ("numba", "libigl")


def closest_engine() -> str:
    """The engine new Surfaces use: ``$KNEENAV_CLOSEST`` if set, else ``"numba"`` where
    numba is installed (``kneenav[fast]``), else ``"libigl"``."""
    name = os.environ.get("KNEENAV_CLOSEST", "").strip().lower()
    if name:
        if name not in CLOSEST_ENGINES:
            raise KneenavError(f"KNEENAV_CLOSEST={name!r}: use one of {', '.join(CLOSEST_ENGINES)}")
        if name == "numba" and importlib.util.find_spec("numba") is None:
            raise KneenavError("KNEENAV_CLOSEST=numba but numba is not installed: "
                               "pip install kneenav[fast]")
        return name
    return "numba" if importlib.util.find_spec("numba") is not None else "libigl"


class _LibiglTree:
    """libigl's AABB tree behind the compiled tree's interface (no warm start)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self.V, self.F = vertices, faces
        self._aabb = igl.AABB()
        self._aabb.init(vertices, faces)

    def query(self, P: np.ndarray, warm=None, ties=None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        sq, tri, C = self._aabb.squared_distance(self.V, self.F, np.ascontiguousarray(P))
        return (np.asarray(sq, dtype=float).reshape(-1),
                np.asarray(tri, dtype=np.int64).reshape(-1), np.asarray(C, dtype=float))

    def tracker(self, n: int) -> _LibiglTree:
        return self

#: A whole or distal femur in millimetres is tens to hundreds of mm across; anything
#: smaller than this is taken to be in metres (or another unit) and refused.
MIN_EXTENT_MM = 1.0
#: no scanner or tracker frame reaches this far (mm); larger coordinates are garbage
MAX_COORDINATE_MM = 1e6


def collision_object(mesh, T=None):
    """A python-fcl collision object (BVH) of a triangle mesh, placed by the 4 x 4 ``T``
    (collision and distance between bone pieces)."""
    import fcl

    T = np.eye(4) if T is None else np.asarray(T, float)
    m = fcl.BVHModel()
    m.beginModel(len(mesh.vertices), len(mesh.faces))
    m.addSubModel(np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int32))
    m.endModel()
    return fcl.CollisionObject(m, fcl.Transform(T[:3, :3], T[:3, 3]))


def robust_extent_mm(vertices) -> float:
    """Largest side of the box holding the 1st-99th percentile of the vertices on each axis.

    A few stray vertices (a segmentation speck, a spike to the origin) cannot make a mesh
    in metres look like millimetres, as the full bounding box would. ``Surface`` applies
    it to the vertices its triangles use, so unreferenced vertices never count.
    """
    V = np.asarray(vertices, dtype=float)
    lo, hi = np.percentile(V, [1.0, 99.0], axis=0)
    return float((hi - lo).max())


def _numeric(x, what: str, name: str, kinds: str) -> np.ndarray:
    """x as a NumPy array of one of the dtype ``kinds``; ragged, non-numeric, complex -> error."""
    if isinstance(x, (dict, str, bytes, set)) or x is None:
        raise KneenavError(f"{name}: {what} must be an N x 3 array of numbers, got "
                           f"{type(x).__name__}")
    try:
        a = np.asarray(x)
    except (ValueError, TypeError) as exc:
        raise KneenavError(f"{name}: {what} must be an N x 3 array of numbers (rows of equal "
                           f"length): {str(exc)[:120]}") from None
    if a.dtype.kind == "c":
        raise KneenavError(f"{name}: {what} are complex numbers; give real coordinates (mm)")
    if a.dtype.kind not in kinds:
        want = "integers" if kinds == "iu" else "real numbers"
        raise KneenavError(f"{name}: {what} must be {want}, got an array of {a.dtype}")
    return a


@dataclass(frozen=True)
class ClosestPoints:
    """Exact closest points on the surface for a batch of query points (mm)."""

    points: np.ndarray  #: N x 3 closest points on the surface
    distances: np.ndarray  #: N unsigned distances (mm)
    triangles: np.ndarray  #: N triangle indices
    normals: np.ndarray  #: N x 3 outward unit normals of those triangles


#: per thread: ICP on every surface keeps the kernel's tie choice (:func:`kernel_ties`)
_EVERY_SURFACE = threading.local()


@contextlib.contextmanager
def kernel_ties():
    """Inside this block (this thread), ICP runs on *every* surface keep the compiled
    kernel's choice of triangle at a tie (as :meth:`Surface.kernel_ties` does for one): exact
    distances and closest points either way, ~1 ms per query cheaper. For pipelines whose
    many cropped and scaled atlas parts need no parity with libigl's choice (the fracture
    malalignment); the knee registration keeps libigl's."""
    old = getattr(_EVERY_SURFACE, "kernel_ties", False)
    _EVERY_SURFACE.kernel_ties = True
    try:
        yield
    finally:
        _EVERY_SURFACE.kernel_ties = old


class Surface:
    """A validated, watertight-or-not triangle mesh in millimetres with an exact distance index.

    Build it from arrays (``Surface(vertices, faces)``), a trimesh (``Surface.from_mesh``)
    or a file (``Surface.load``: STL, PLY, OBJ, OFF and the other formats trimesh reads).
    The AABB tree is built once, in the constructor. Zero-area triangles are dropped when
    they are at most 1% of the mesh (``drop_degenerate=None``) and refused beyond that;
    ``True``/``False`` always drops / always refuses.
    """

    def __init__(
        self,
        vertices,
        faces,
        *,
        name: str = "surface",
        drop_degenerate: bool | None = None,
        check_units: bool = True,
    ) -> None:
        V = _numeric(vertices, "vertex coordinates", name, "fiu")
        F = _numeric(faces, "face indices", name, "iu")
        if V.ndim != 2 or V.shape[1] != 3 or len(V) == 0:
            raise KneenavError(f"{name}: mesh has no vertices (vertex array shape {V.shape})")
        if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
            raise KneenavError(f"{name}: mesh has no triangles (face array shape {F.shape})")
        if not np.isfinite(V).all():
            raise KneenavError(
                f"{name}: {int((~np.isfinite(V).all(axis=1)).sum())} vertices are NaN or inf; "
                "repair the mesh before using it"
            )
        V = V.astype(float)
        if F.dtype.kind == "u" and F.size and F.max() > np.iinfo(np.int64).max:
            raise KneenavError(f"{name}: faces reference vertices that do not exist")
        F = F.astype(np.int64)
        if F.min() < 0 or F.max() >= len(V):
            raise KneenavError(f"{name}: faces reference vertices that do not exist")
        big = float(np.abs(V).max())
        if big > MAX_COORDINATE_MM:
            raise KneenavError(
                f"{name}: a vertex lies {big:.3g} mm from the origin; kneenav works in "
                f"millimetres within {MAX_COORDINATE_MM:.0g} mm of the scanner origin: check "
                "the units and remove stray vertices"
            )
        tri = V[F]
        area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        extent = robust_extent_mm(V[np.unique(F)])
        degenerate = area2 <= 1e-12 * max(extent, 1e-300) ** 2
        n_bad = int(degenerate.sum())
        if n_bad:
            # A stray sliver (common in segmented bone meshes) changes no distance query;
            # many of them mean the mesh is broken.
            allowed = drop_degenerate if drop_degenerate is not None else n_bad <= 0.01 * len(F)
            if not allowed:
                raise KneenavError(
                    f"{name}: {n_bad} of {len(F)} triangles are degenerate (zero area); "
                    "repair the mesh or pass drop_degenerate=True to discard them"
                )
            F = F[~degenerate]
            if len(F) == 0:
                raise KneenavError(f"{name}: every triangle is degenerate")
        #: number of zero-area triangles discarded on construction
        self.dropped_degenerate = n_bad
        if check_units and extent < MIN_EXTENT_MM:
            raise KneenavError(
                f"{name}: the mesh is only {extent:.4g} units across (1st-99th percentile of "
                "its triangles' vertices); kneenav works in millimetres and this looks like "
                "metres: scale the vertices by 1000 (and remove stray vertices)"
            )
        self.name = name
        self.vertices = np.ascontiguousarray(V)
        self.faces = np.ascontiguousarray(F)
        self.mesh = trimesh.Trimesh(self.vertices, self.faces, process=False)
        self.face_normals = np.asarray(self.mesh.face_normals, dtype=float)
        self._tree = None  # the compiled closest-point tree, built on the first query
        self._trackers = threading.local()  # per thread: the last Tracker of each size
        self._extent = float(np.ptp(self.vertices, axis=0).max())  # every ICP checks units

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_mesh(cls, mesh: trimesh.Trimesh, **kwargs) -> Surface:
        """Wrap a trimesh.Trimesh."""
        if not isinstance(mesh, trimesh.Trimesh):
            raise KneenavError(f"expected a triangle mesh, got {type(mesh).__name__}")
        return cls(mesh.vertices, mesh.faces, **kwargs)

    @classmethod
    def load(cls, path, **kwargs) -> Surface:
        """Read a mesh file (STL/PLY/OBJ/OFF, ...) in millimetres."""
        from .io import input_file, read_mesh

        p = input_file(path, "mesh file")
        kwargs.setdefault("name", p.name)
        return cls.from_mesh(read_mesh(p), **kwargs)

    # ------------------------------------------------------------------ geometry
    @property
    def bounds(self) -> np.ndarray:
        """2 x 3 axis-aligned bounding box (mm)."""
        return np.array([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    @property
    def extent_mm(self) -> float:
        """Largest bounding-box side (mm)."""
        return self._extent

    @property
    def vertex_normals(self) -> np.ndarray:
        """Area-weighted outward vertex normals."""
        return np.asarray(self.mesh.vertex_normals, dtype=float)

    @property
    def is_watertight(self) -> bool:
        return bool(self.mesh.is_watertight)

    def __repr__(self) -> str:
        return f"Surface({self.name!r}, {len(self.vertices)} vertices, {len(self.faces)} faces)"

    # ------------------------------------------------------------------ queries
    @property
    def engine(self) -> str:
        """The closest-point engine of this Surface (fixed by its first query)."""
        return self.tree.engine

    @property
    def tree(self):
        """The exact closest-point tree of :func:`closest_engine`, built once."""
        if self._tree is None:
            engine = closest_engine()
            if engine == "numba":
                from .closest import TriangleTree  # numba compiles/loads on first use only

                tree = TriangleTree(self.vertices, self.faces)
            else:
                tree = _LibiglTree(self.vertices, self.faces)
            tree.engine = engine
            self._tree = tree
        return self._tree

    def closest(self, points) -> ClosestPoints:
        """Exact closest points on the surface for N x 3 query points (mm)."""
        P = np.ascontiguousarray(as_points(points, name="query points"), dtype=float)
        sq, tri, C = self.tree.query(P)
        return ClosestPoints(
            points=C,
            distances=np.sqrt(np.maximum(sq, 0.0)),
            triangles=tri,
            normals=self.face_normals[tri],
        )

    def closest_raw(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unchecked fast path: (squared distances, triangle ids, closest points)."""
        return self.tree.query(P)

    def tracker(self, n: int):
        """A warm-started exact query for n points that move between queries (ICP):
        ``tracker(n).query(P)`` answers as :meth:`closest_raw` does.

        The last tracker of each size is kept per thread and handed out again, so the next
        stage (or the next registration of the same points) starts warm. Its state only
        bounds the search: answers are exact whatever points it followed before, and ties
        are settled by a fixed rule, so they do not depend on that history either (libigl's
        choice, or inside :meth:`kernel_ties` the kernel's).
        """
        pool = getattr(self._trackers, "pool", None)
        if pool is None:
            pool = self._trackers.pool = {}
        t = pool.get(int(n))
        # the compiled engine's tracker kind (kneenav.closest.TRACKER_KIND) may change
        kind = getattr(sys.modules.get("kneenav.closest"), "TRACKER_KIND", None)
        if t is None or getattr(t, "kind", kind) != kind:
            if len(pool) >= 4:
                pool.clear()
            t = pool[int(n)] = self.tree.tracker(int(n))
        if hasattr(t, "libigl_ties"):
            t.libigl_ties = not (getattr(self._trackers, "kernel_ties", False)
                                 or getattr(_EVERY_SURFACE, "kernel_ties", False))
        return t

    @contextlib.contextmanager
    def kernel_ties(self):
        """Inside this block (this thread), ICP runs started on this surface keep the
        compiled kernel's choice of triangle where a closest point lies on a shared edge or
        corner (see :mod:`kneenav.closest`): the same distances and closest points, ~1 ms per
        query cheaper, a tie's face normal possibly the neighbour's. For work whose outcome
        is only compared, not returned (the method's basin-check restarts)."""
        old = getattr(self._trackers, "kernel_ties", False)
        self._trackers.kernel_ties = True
        try:
            yield self
        finally:
            self._trackers.kernel_ties = old

    def distances(self, points) -> np.ndarray:
        """Exact unsigned distances (mm) of N x 3 points (ties need no settling here); warm
        from the last query of as many points, e.g. the registration that just ended."""
        P = np.ascontiguousarray(as_points(points, name="query points"), dtype=float)
        sq = self.tracker(len(P)).query(P, ties=False)[0]
        return np.sqrt(np.maximum(sq, 0.0))

    def signed_distance(self, points) -> np.ndarray:
        """Signed distance (mm): negative inside the bone, positive outside.

        Uses the prebuilt index: the sign comes from the closest triangle's normal, and
        from the generalised winding number where the closest point lies on an edge or
        vertex whose neighbouring normals disagree.
        """
        P = as_points(points, name="query points")
        cp = self.closest(P)
        v = P - cp.points
        dot = np.einsum("ij,ij->i", v, cp.normals)
        sign = np.where(dot >= 0.0, 1.0, -1.0)
        ambiguous = np.abs(dot) < 0.5 * cp.distances
        if ambiguous.any():
            w = igl.fast_winding_number(self.vertices, self.faces,
                                        np.ascontiguousarray(P[ambiguous]))
            sign[ambiguous] = np.where(np.asarray(w) > 0.5, -1.0, 1.0)
        return sign * cp.distances

    def sample(self, n: int, rng: np.random.Generator, mask_faces=None) -> np.ndarray:
        """Area-uniform random points on the surface (optionally only on ``mask_faces``)."""
        faces = self.faces if mask_faces is None else self.faces[mask_faces]
        if len(faces) == 0:
            raise KneenavError("cannot sample: the selected surface region has no triangles")
        tri = self.vertices[faces]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        idx = rng.choice(len(faces), size=n, p=area / area.sum())
        u, v = rng.random(n), rng.random(n)
        flip = u + v > 1
        u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
        t = tri[idx]
        return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])

    def transformed(self, T) -> Surface:
        """A new Surface with every vertex mapped through the 4 x 4 transform T."""
        from .transforms import apply, as_transform

        T = as_transform(T)
        F = self.faces if np.linalg.det(T[:3, :3]) > 0 else self.faces[:, ::-1]
        return Surface(apply(T, self.vertices), F, name=self.name, check_units=False)
