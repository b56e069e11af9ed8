"""Mirroring: a left femur becomes a right one (and back), so one atlas serves both sides."""

from __future__ import annotations

import numpy as np
import trimesh

from ..errors import KneenavError
from ..surface import Surface
from .landmarks import FemurLandmarks

__all__ = ["mirror", "reflection", "sagittal_reflection"]


def reflection(point, normal) -> np.ndarray:
    """4 x 4 reflection across the plane through ``point`` (mm) with normal ``normal``."""
    n = np.asarray(normal, dtype=float)
    nn = np.linalg.norm(n)
    if not np.isfinite(nn) or nn < 1e-12:
        raise KneenavError("mirror plane normal must be a finite non-zero vector")
    n = n / nn
    T = np.eye(4)
    T[:3, :3] -= 2.0 * np.outer(n, n)
    T[:3, 3] = 2.0 * np.dot(np.asarray(point, dtype=float), n) * n
    return T


def sagittal_reflection(landmarks: FemurLandmarks) -> np.ndarray:
    """4 x 4 reflection across the femur's sagittal plane through its knee centre.

    Maps a femur onto its contralateral mirror image in its own mesh coordinates; the knee
    centre, mechanical axis and AP axis stay where they are.
    """
    return reflection(landmarks.knee_center, landmarks.sagittal_normal)


def mirror(
    mesh_or_surface, landmarks: FemurLandmarks | None = None, *, plane=None
) -> tuple[Surface, FemurLandmarks | None, np.ndarray]:
    """Reflect a femur (and its landmarks) into the other side's femur.

    The plane is ``plane=(point, normal)`` if given, else the femur's own sagittal plane
    (through the knee centre, normal frame +x) when ``landmarks`` are given, else the
    mesh-coordinate plane x = 0. Vertices are reflected, face winding is flipped so normals
    stay outward, and the landmarks' side flips (left <-> right). Returns
    ``(surface, landmarks_or_None, T)`` with T the 4 x 4 reflection applied.
    """
    if isinstance(mesh_or_surface, Surface):
        surface = mesh_or_surface
    elif isinstance(mesh_or_surface, trimesh.Trimesh):
        surface = Surface.from_mesh(mesh_or_surface)
    else:
        raise KneenavError(
            f"mirror expects a Surface or trimesh.Trimesh, got {type(mesh_or_surface).__name__}"
        )
    if plane is not None:
        T = reflection(*plane)
    elif landmarks is not None:
        T = sagittal_reflection(landmarks)
    else:
        T = reflection((0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
    out = surface.transformed(T)  # flips the face winding for det < 0
    out.name = surface.name + " (mirrored)"
    lm = landmarks.transformed(T) if landmarks is not None else None
    return out, lm, T
