"""Contact of reduced fragments: python-fcl collision, interpenetration depth and gap."""

from __future__ import annotations

import numpy as np
import trimesh

from ..surface import Surface

__all__ = ["contact"]


def _around(mesh: trimesh.Trimesh, point, radius_mm: float) -> trimesh.Trimesh:
    keep = np.linalg.norm(mesh.triangles_center - np.asarray(point), axis=1) <= radius_mm
    if not keep.any():
        return mesh
    return mesh.submesh([np.flatnonzero(keep)], append=True)


def contact(proximal: trimesh.Trimesh, distal: trimesh.Trimesh, near=None,
            radius_mm: float = 60.0) -> tuple[float, float, float]:
    """(interpenetration depth, deepest vertex, gap) in mm of two fragment meshes as placed.

    ``near`` (a point, mm) limits both meshes to ``radius_mm`` around it (the fracture).

    python-fcl decides whether they collide and measures the gap when they do not. The
    depth is how far the vertices of one mesh that lie inside the other reach (signed
    distances): the median over those vertices of either mesh, the larger of the two. CT
    surfaces of rough faces interpenetrate at their noise level even when exactly reduced
    (on the synthetic truth: median 0.16-0.18 mm, deepest vertex 0.9-1.0 mm), so the median
    measures a systematic overlap and the deepest vertex is reported beside it.
    """
    import fcl

    from ..ct.simulate import fcl_object

    if near is not None:  # only the surroundings of the fracture can touch
        proximal, distal = _around(proximal, near, radius_mm), _around(distal, near, radius_mm)
    a, b = fcl_object(proximal), fcl_object(distal)
    if not fcl.collide(a, b, fcl.CollisionRequest(), fcl.CollisionResult()):
        gap = float(fcl.distance(a, b, fcl.DistanceRequest(), fcl.DistanceResult()))
        return 0.0, 0.0, gap
    depth = deepest = 0.0
    for mesh, other in ((proximal, distal), (distal, proximal)):
        d = -Surface.from_mesh(mesh, check_units=False).signed_distance(other.vertices)
        d = d[d > 0]
        if len(d):
            depth = max(depth, float(np.median(d)))
            deepest = max(deepest, float(d.max()))
    return depth, deepest, 0.0
