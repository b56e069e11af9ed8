"""Interpenetration of bone pieces (python-fcl): do they overlap, how deep, how far apart."""

from __future__ import annotations

from dataclasses import dataclass

import fcl
import numpy as np
import trimesh

from ..surface import Surface

__all__ = ["Contact", "contact", "overlaps"]


def _model(mesh: trimesh.Trimesh) -> fcl.CollisionObject:
    bvh = fcl.BVHModel()
    bvh.beginModel(len(mesh.vertices), len(mesh.faces))
    bvh.addSubModel(np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int32))
    bvh.endModel()
    return fcl.CollisionObject(bvh, fcl.Transform())


@dataclass(frozen=True)
class Contact:
    """Two pieces: ``overlap`` (surfaces cross, or one lies inside the other), ``depth_mm``
    (deepest vertex of either inside the other, 0 without overlap; bone meshes are finely
    triangulated, so vertices sample their surfaces) and ``gap_mm`` (closest distance, 0 with
    overlap)."""

    overlap: bool
    depth_mm: float
    gap_mm: float


def overlaps(a: trimesh.Trimesh, b: trimesh.Trimesh, _models=None) -> bool:
    """True when the two closed meshes' surfaces intersect (fcl BVH collision)."""
    ma, mb = _models or (_model(a), _model(b))
    return bool(fcl.collide(ma, mb, fcl.CollisionRequest(), fcl.CollisionResult()))


def _depth(a: trimesh.Trimesh, b: trimesh.Trimesh) -> float:
    sb = Surface.from_mesh(b, check_units=False)
    d = sb.signed_distance(np.asarray(a.vertices, float))
    return float(max(0.0, -d.min()))


def _inside(point: np.ndarray, mesh: trimesh.Trimesh) -> bool:
    return bool(Surface.from_mesh(mesh, check_units=False).signed_distance(point[None])[0] < 0)


def contact(a: trimesh.Trimesh, b: trimesh.Trimesh) -> Contact:
    """Overlap, penetration depth and gap (mm) between two closed bone meshes."""
    models = (_model(a), _model(b))
    crossing = overlaps(a, b, models)
    # no crossing surfaces but one piece wholly inside the other is an overlap too
    if crossing or _inside(np.asarray(a.vertices[0], float), b) or _inside(
            np.asarray(b.vertices[0], float), a):
        return Contact(True, max(_depth(a, b), _depth(b, a)), 0.0)
    res = fcl.DistanceResult()
    gap = fcl.distance(*models, fcl.DistanceRequest(), res)
    return Contact(False, 0.0, float(max(gap, 0.0)))
