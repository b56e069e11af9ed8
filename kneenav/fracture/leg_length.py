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

__all__ = ["leg_length_mm", "mesh_volume_mm3", "voxel_volume_mm3"]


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
