"""Leg length from the comminution: missing bone volume / mean bone cross-section area.

By Cavalieri's principle the bone between two parallel cuts of a straight shaft has the
volume ``A * L`` (A the area of a cross-section perpendicular to the shaft, L the length
along it), so ``L = V / A``. A is the mean of the two full sections that border the gap,
V the total volume of the comminution pieces: from exact closed meshes (trimesh volume,
planar sections) or from voxel counts of a label volume.
"""

from __future__ import annotations

import numpy as np
import trimesh

from ..errors import KneenavError
from .align import crop
from .frame import section_moments

__all__ = ["leg_length_mm", "leg_length_profile_mm", "mesh_volume_mm3", "voxel_volume_mm3",
           "area_profile", "atlas_leg_length_mm", "cap_plane", "MAX_GAP_MM"]

#: the longest missing segment the leg-length profile searches (mm)
MAX_GAP_MM = 150.0


def mesh_volume_mm3(meshes) -> float:
    """Total enclosed volume (mm^3) of closed meshes (one or a list)."""
    if isinstance(meshes, trimesh.Trimesh):
        meshes = [meshes]
    total = 0.0
    for i, m in enumerate(meshes):
        if not m.is_watertight:
            raise KneenavError(f"comminution piece {i} is not a closed mesh, so its volume is "
                               "undefined; close (cap) the mesh or give a label volume")
        total += abs(float(m.volume))
    return total


def voxel_volume_mm3(labels: np.ndarray, label: int, spacing) -> float:
    """Volume (mm^3) of the voxels carrying ``label`` (spacing in mm per axis)."""
    sp = np.asarray(spacing, float)
    if sp.shape != (3,) or not (np.isfinite(sp).all() and (sp > 0).all()):
        raise KneenavError(f"voxel spacing must be 3 positive mm values, got {spacing!r}")
    return float(np.count_nonzero(np.asarray(labels) == label)) * float(np.prod(sp))


def leg_length_mm(volume_mm3: float, areas_mm2) -> float:
    """Missing bone length (mm): comminution volume over the mean bordering section area."""
    a = np.asarray(areas_mm2, float).ravel()
    if a.size == 0 or not np.isfinite(a).all() or (a <= 0).any():
        raise KneenavError(f"the gap-bordering cross-section areas must be positive, got {a}; "
                           "no full cross-section was found next to the fracture")
    if not np.isfinite(volume_mm3) or volume_mm3 < 0:
        raise KneenavError(f"the comminution volume must be >= 0 mm^3, got {volume_mm3}")
    return float(volume_mm3 / a.mean())


def area_profile(mesh: trimesh.Trimesh, origin, normal, offsets_mm,
                 closed: bool | None = None) -> np.ndarray:
    """Cross-section areas (mm^2) of a mesh on the planes ``origin + offset * normal``
    (``closed``: as for :func:`kneenav.fracture.frame.section_moments`)."""
    n = np.asarray(normal, float)
    n = n / np.linalg.norm(n)
    return np.array([a for a, _ in section_moments(mesh, origin, n, offsets_mm, closed)])


def leg_length_profile_mm(volume_mm3: float, depths_mm, areas_mm2, cos_tilt: float = 1.0) -> float:
    """Missing length (mm) along the shaft whose bone holds the comminution volume.

    ``areas_mm2`` are the bone's section areas on planes parallel to the proximal fracture
    surface at ``depths_mm`` (ascending, from 0 at that surface) below it: the registered
    atlas's, calibrated to the patient's own gap-bordering sections. The depth at which the
    accumulated volume equals the comminution's, divided by ``cos_tilt`` (the cosine of the
    fracture plane's tilt from transverse), is the length along the shaft. Exact for any
    shaft shape and a planar oblique fracture when the atlas is the patient's own femur,
    where the two-section mean of :func:`leg_length_mm` assumes a straight taper.
    """
    d = np.asarray(depths_mm, float)
    a = np.asarray(areas_mm2, float)
    if d.ndim != 1 or len(d) < 2 or a.shape != d.shape or not (np.diff(d) > 0).all():
        raise KneenavError("the area profile must hold >= 2 areas at ascending depths")
    if not (0.1 <= cos_tilt <= 1.0):
        raise KneenavError(f"the fracture plane's tilt cosine must lie in [0.1, 1], got {cos_tilt}")
    if not np.isfinite(volume_mm3) or volume_mm3 < 0:
        raise KneenavError(f"the comminution volume must be >= 0 mm^3, got {volume_mm3}")
    if (a[:2] <= 0).any():
        raise KneenavError("the atlas has no bone section at the top of the gap: is the "
                           "proximal fragment registered to it?")
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (a[1:] + a[:-1]) * np.diff(d))])
    if volume_mm3 > cum[-1]:
        raise KneenavError(f"the comminution ({volume_mm3:.0f} mm^3) is more bone than the "
                           f"atlas holds over {d[-1]:.0f} mm of shaft below the fracture")
    return float(np.interp(volume_mm3, cum, d) / cos_tilt)


def cap_plane(mesh, mask, end: str) -> tuple[np.ndarray, np.ndarray]:
    """(centroid, unit normal pointing proximal) of a fragment's fracture surface at its
    ``end`` ("distal": the lower half of the piece, "proximal": the upper half)."""
    mid = 0.5 * sum(mesh.bounds[:, 2])
    zc = mesh.triangles_center[:, 2]
    sel = mask & ((zc < mid) if end == "distal" else (zc > mid))
    w = mesh.area_faces[sel]
    c = np.average(mesh.triangles_center[sel], axis=0, weights=w)
    n = np.average(mesh.face_normals[sel], axis=0, weights=w)
    n = n / np.linalg.norm(n)
    return c, (n if n[2] > 0 else -n)


def atlas_leg_length_mm(volume, prox_w, mask_p, A_w, sections) -> float:
    """Leg length from the atlas's bone below the proximal fracture surface (a plane fitted
    to it), calibrated to the patient's own full sections (``[(z, area), ...]``)."""
    if volume <= 0:
        return 0.0
    c, n = cap_plane(prox_w, mask_p, "distal")
    # first only as deep as twice the two-section estimate (+ 20 mm), the whole range if
    # the comminution holds more bone than that
    guess = volume / max(np.mean([a for _, a in sections]), 1e-9)
    reach = min(MAX_GAP_MM, 2.0 * np.ceil((2.0 * guess + 20.0) / 2.0))
    while True:
        try:
            return _leg_length_to(volume, c, n, A_w, sections, reach)
        except KneenavError:
            if reach >= MAX_GAP_MM:
                raise
            reach = MAX_GAP_MM


def _leg_length_to(volume, c, n, A_w, sections, reach) -> float:
    depths = np.arange(0.0, reach + 2.0, 2.0)
    zs = np.array([z for z, _ in sections])
    A_gap = crop(A_w, min(c[2] - reach - 30.0, zs.min() - 10.0),
                 max(c[2] + 30.0, zs.max() + 10.0)).mesh
    # (a crop of the closed atlas, 10-30 mm beyond every plane: each section is closed)
    areas = area_profile(A_gap, c, n, -depths, closed=True)
    # patient / atlas area ratio at the gap-bordering full sections, linear along the gap
    ratio = np.array([a / max(area_profile(A_gap, [0, 0, z], [0, 0, 1], [0.0], True)[0],
                              1e-9) for z, a in sections])
    z_at = c[2] - depths / max(n[2], 1e-3)
    order = np.argsort(zs)
    k = np.interp(z_at, zs[order], ratio[order])
    return leg_length_profile_mm(volume, depths, areas * k, cos_tilt=float(n[2]))
