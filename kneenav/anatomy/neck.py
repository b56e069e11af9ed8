"""The femoral neck axis and femoral version (anteversion), measured on the bone surface.

The neck axis is the line through the femoral head centre and the area centroids of the
neck's cross-sections (the method of Murphy et al., J Bone Joint Surg Am 69:1169, 1987,
on a surface model): of the cross-sections perpendicular to the current axis 0.7-1.6 head
radii from the head centre, the narrowest and its neighbours up to 25 % wider (the neck,
not the head or the trochanteric flare); their centroids' line through the head centre is
the next axis, until it turns by less than 0.01 deg. Version is the angle, in the plane
perpendicular to the shaft (anatomic) axis, between that neck axis and the posterior
condylar line: the femoral torsion a periaxial malrotation is measured against
(anteversion +, either side).

Plausibility (each failure a :class:`KneenavError` saying what to check): the iteration
converges, every section finds the neck, the narrowest neck section is at most 80 % of the
head's great circle, the neck-shaft angle lies in ``NECK_SHAFT_RANGE_DEG`` and the version
in ``VERSION_RANGE_DEG``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from shapely.geometry import Point

from ..errors import KneenavError
from .landmarks import FemurLandmarks

__all__ = ["FemoralNeck", "femoral_neck", "femoral_version_deg", "NECK_SHAFT_RANGE_DEG",
           "VERSION_RANGE_DEG"]

#: the planes searched for the neck, in head radii from the head centre ...
SECTION_RADII = np.linspace(0.7, 1.6, 10)
#: ... of which the neck is the narrowest and its neighbours up to this much wider (the
#: head and the trochanteric flare are wider)
NECK_WIDENING = 1.25
#: plausible neck-shaft angle (deg): coxa vara to coxa valga, with margin
NECK_SHAFT_RANGE_DEG = (100.0, 160.0)
#: plausible femoral version (deg): marked retroversion to marked anteversion
VERSION_RANGE_DEG = (-30.0, 60.0)
#: the narrowest neck section is at most this fraction of the head's great circle (real
#: necks: ~0.45)
ISTHMUS_MAX = 0.8
#: the shell (head radii) whose surface points the first neck direction
START_SHELL = (1.15, 1.45)
_MAX_STEPS = 30
_CONVERGED_DEG = 0.01


@dataclass(frozen=True)
class FemoralNeck:
    """The femoral neck axis of one femur (mesh coordinates, mm / deg)."""

    head_center: np.ndarray
    #: unit vector from the head centre along the neck toward the shaft
    direction: np.ndarray
    head_radius_mm: float
    neck_shaft_angle_deg: float
    #: the narrowest of the neck sections (mm^2)
    isthmus_area_mm2: float
    steps: int


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _head_radius(V: np.ndarray, N: np.ndarray, c: np.ndarray, r0: float) -> float:
    """Median distance from the head centre of the outward-facing surface near the sphere."""
    D = V - c
    d = np.linalg.norm(D, axis=1)
    radial = np.einsum("ij,ij->i", D, N) / np.maximum(d, 1e-9)
    sel = (np.abs(d - r0) < 0.3 * r0) & (radial > 0.95)
    if sel.sum() < 30:
        raise KneenavError("no femoral head surface around the hip centre: the landmarks do "
                           "not belong to this mesh; re-detect them on it")
    return float(np.median(d[sel]))


def _neck_sections(mesh: trimesh.Trimesh, c, d, r) -> tuple[np.ndarray, np.ndarray]:
    """Area centroids (K x 3) and areas of the neck sections perpendicular to ``d``."""
    heights = SECTION_RADII * r
    paths = mesh.section_multiplane(plane_origin=c, plane_normal=d, heights=heights)
    cents, areas = [], []
    for h, p in zip(heights, paths, strict=True):
        polys = []
        if p is not None:
            # the point on the axis, c + h d, in the section's own 2-D coordinates
            T = np.asarray(p.metadata["to_3D"], float)
            o2 = np.linalg.solve(T, np.r_[c + h * d, 1.0])[:2]
            polys = [q for q in p.polygons_full if q.contains(Point(o2))]
        if not polys:  # the axis leaves the bone here
            cents.append(np.full(3, np.nan))
            areas.append(np.inf)
            continue
        q = min(polys, key=lambda q: q.area)
        cents.append((T @ np.r_[q.centroid.x, q.centroid.y, 0.0, 1.0])[:3])
        areas.append(q.area)
    areas = np.array(areas)
    k = int(np.argmin(areas))
    if not np.isfinite(areas[k]):
        raise KneenavError("no femoral neck cross-section around the neck axis: the hip centre "
                           "or the shaft axis is wrong for this mesh; re-detect the landmarks")
    lo = hi = k  # the narrowest section and its contiguous neighbours not much wider
    while lo > 0 and areas[lo - 1] <= NECK_WIDENING * areas[k]:
        lo -= 1
    while hi < len(areas) - 1 and areas[hi + 1] <= NECK_WIDENING * areas[k]:
        hi += 1
    if hi - lo < 2:
        raise KneenavError("the femoral neck is shorter than three sections: the proximal "
                           "femur is not a head on a neck; check the mesh")
    return np.array(cents)[lo:hi + 1], areas[lo:hi + 1]


def femoral_neck(mesh, landmarks: FemurLandmarks) -> FemoralNeck:
    """The femoral neck axis of ``mesh`` (a whole femur with the head) from its landmarks."""
    m = mesh.mesh if hasattr(mesh, "mesh") else mesh
    if not isinstance(m, trimesh.Trimesh):
        raise KneenavError(f"expected a femur mesh, got {type(mesh).__name__}")
    c = np.asarray(landmarks.hip_center, float)
    z = _unit(landmarks.anatomic_axis_direction)
    r0 = float(landmarks.info.get("head_radius_mm", 22.0)) if landmarks.info else 22.0
    near = np.linalg.norm(m.triangles_center - c, axis=1) < 3.0 * r0
    if near.sum() < 100:
        raise KneenavError("the mesh has no femoral head at the hip centre landmark: give a "
                           "whole femur with its head, and landmarks detected on it")
    local = m.submesh([np.flatnonzero(near)], append=True)
    r = _head_radius(local.vertices, local.vertex_normals, c, r0)
    # start: toward the bone surface in a shell just beyond the head (the neck's ring)
    fc = local.triangles_center - c
    dist = np.linalg.norm(fc, axis=1)
    shell = (dist > START_SHELL[0] * r) & (dist < START_SHELL[1] * r)
    if shell.sum() < 30:
        raise KneenavError("no femoral neck beyond the head at the hip centre landmark: give "
                           "a whole femur with its head and neck")
    d = _unit((local.area_faces[shell, None] * fc[shell]).sum(0))
    steps = 0
    while steps < _MAX_STEPS:
        steps += 1
        cents, areas = _neck_sections(local, c, d, r)
        U = cents - c
        w, v = np.linalg.eigh(U.T @ U)
        new = v[:, -1] * np.sign(v[:, -1] @ U.sum(0))
        turn = np.degrees(np.arccos(np.clip(new @ d, -1.0, 1.0)))
        if turn < _CONVERGED_DEG:
            d = new
            break
        d = _unit(d + new)  # half steps: the window of neck sections moves with the axis
    if turn >= _CONVERGED_DEG:
        raise KneenavError(f"the femoral neck axis did not settle in {_MAX_STEPS} steps: the "
                           "proximal femur is not a head on a neck; check the mesh")
    nsa = float(np.degrees(np.arccos(np.clip(d @ z, -1.0, 1.0))))
    lo, hi = NECK_SHAFT_RANGE_DEG
    if not lo <= nsa <= hi:
        raise KneenavError(f"the femoral neck axis makes {nsa:.0f} deg with the shaft, outside "
                           f"{lo:.0f}-{hi:.0f} deg: the hip centre or the shaft axis is wrong")
    isthmus = float(areas.min())
    if isthmus >= ISTHMUS_MAX * np.pi * r * r:
        raise KneenavError(f"the femoral neck's narrowest section ({isthmus:.0f} mm^2) is over "
                           f"{ISTHMUS_MAX:.0%} of the head's great circle: this is not a femoral "
                           "neck; check the mesh")
    return FemoralNeck(c, d, r, nsa, isthmus, steps)


def femoral_version_deg(mesh, landmarks: FemurLandmarks, neck: FemoralNeck | None = None
                        ) -> float:
    """Femoral version (anteversion +, deg, either side): the neck axis against the posterior
    condylar line, both projected perpendicular to the shaft (anatomic) axis."""
    neck = femoral_neck(mesh, landmarks) if neck is None else neck
    z = _unit(landmarks.anatomic_axis_direction)
    x = landmarks.side_sign * np.asarray(landmarks.posterior_condylar_axis, float)
    x = _unit(x - (x @ z) * z)  # toward the patient's right
    y = np.cross(z, x)  # anterior
    u = -neck.direction  # toward the head
    medial = -landmarks.side_sign * (u @ x)
    v = float(np.degrees(np.arctan2(u @ y, medial)))
    lo, hi = VERSION_RANGE_DEG
    if not lo <= v <= hi:
        raise KneenavError(f"femoral version {v:.0f} deg is outside {lo:.0f}-{hi:.0f} deg: the "
                           "condylar landmarks or the neck axis are wrong; check them")
    return v
