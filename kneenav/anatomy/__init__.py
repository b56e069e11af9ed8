"""Femoral anatomy: landmarks, axes, planes, automatic detection, digitization regions."""

from .detection import detect_landmarks, detect_side, fit_sphere
from .landmarks import FemurLandmarks
from .mirror import mirror, reflection
from .neck import FemoralNeck, femoral_neck, femoral_version_deg
from .plausibility import PlausibleFemur, check_plausible

__all__ = [
    "FemoralNeck",
    "FemurLandmarks",
    "PlausibleFemur",
    "check_plausible",
    "detect_landmarks",
    "detect_side",
    "femoral_neck",
    "femoral_version_deg",
    "fit_sphere",
    "mirror",
    "reflection",
]
