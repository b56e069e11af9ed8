"""Interpenetration of bone pieces (python-fcl): do they overlap, how deep, how far apart."""

from __future__ import annotations

from dataclasses import dataclass

import fcl
import numpy as np
import trimesh

from ..surface import Surface, collision_object

__all__ = ["Contact", "contact", "overlaps"]


@dataclass(frozen=True)
class Contact:
    """Two pieces: ``overlap`` (surfaces cross, or one lies inside the other), ``depth_mm``
    (deepest vertex of either inside the other, 0 without overlap; bone meshes are finely
    triangulated, so vertices sample their surfaces), ``gap_mm`` (closest distance, 0 with
    overlap) and ``median_depth_mm`` (the median over the vertices of one piece that lie
    inside the other, the larger of the two: CT surfaces of rough faces interpenetrate at
    their noise level even when exactly reduced, on the synthetic truth median 0.16-0.18 mm
    and deepest vertex 0.9-1.0 mm, so the median measures a systematic overlap)."""

    overlap: bool
    depth_mm: float
    gap_mm: float
    median_depth_mm: float = 0.0


def overlaps(a: trimesh.Trimesh, b: trimesh.Trimesh, _models=None) -> bool:
    """True when the two meshes' surfaces intersect (fcl BVH collision)."""
    ma, mb = _models or (collision_object(a), collision_object(b))
    return bool(fcl.collide(ma, mb, fcl.CollisionRequest(), fcl.CollisionResult()))


def _around(mesh: trimesh.Trimesh, point, radius_mm: float) -> trimesh.Trimesh:
    keep = np.linalg.norm(mesh.triangles_center - np.asarray(point), axis=1) <= radius_mm
    if not keep.any():
        return mesh
    return mesh.submesh([np.flatnonzero(keep)], append=True)


def contact(a: trimesh.Trimesh, b: trimesh.Trimesh, *, near=None,
            radius_mm: float = 60.0) -> Contact:
    """Overlap, penetration depths and gap (mm) between two bone meshes as placed.

    ``near`` (a point, mm) limits both meshes to ``radius_mm`` around it (the fracture:
    only its surroundings can touch). Closed meshes are also checked for one lying wholly
    inside the other; the open patches cut out around ``near`` have no inside, so they are
    judged by their crossing surfaces alone.
    """
    if near is not None:
        a, b = _around(a, near, radius_mm), _around(b, near, radius_mm)
    models = (collision_object(a), collision_object(b))
    surfaces = {}

    def inside_of(other, points):  # signed distance < 0: inside ``other``
        key = id(other)
        if key not in surfaces:
            surfaces[key] = Surface.from_mesh(other, check_units=False)
        return -surfaces[key].signed_distance(np.asarray(points, float))

    crossing = overlaps(a, b, models)
    contained = near is None and not crossing and (
        inside_of(b, a.vertices[:1])[0] > 0 or inside_of(a, b.vertices[:1])[0] > 0)
    if not (crossing or contained):
        gap = fcl.distance(*models, fcl.DistanceRequest(), fcl.DistanceResult())
        return Contact(False, 0.0, float(max(gap, 0.0)))
    deepest = median = 0.0
    for mesh, other in ((a, b), (b, a)):
        d = inside_of(other, mesh.vertices)
        d = d[d > 0]
        if len(d):
            deepest = max(deepest, float(d.max()))
            median = max(median, float(np.median(d)))
    return Contact(True, deepest, 0.0, median)
