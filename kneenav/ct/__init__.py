"""From a CT scan to bone surfaces and fragments: thresholds, marching cubes, identification.

``bone_surface(volume)`` extracts the outer bone surface in patient coordinates (LPS, mm);
``kneenav.ct.simulate`` makes synthetic fractured CTs with ground truth;
``kneenav.ct.fragments`` labels the fragments of a broken bone.
"""

from .surface import (
    DEFAULT_THRESHOLD_HU,
    BoneSurface,
    ComponentStats,
    bone_field,
    bone_surface,
    crop_to_bone,
    write_mesh,
)

__all__ = [
    "DEFAULT_THRESHOLD_HU",
    "BoneSurface",
    "ComponentStats",
    "bone_field",
    "bone_surface",
    "crop_to_bone",
    "write_mesh",
]
