"""Femoral anatomy: landmarks, axes, planes, automatic detection, digitization regions."""

from .detection import detect_landmarks, detect_side, fit_sphere
from .landmarks import FemurLandmarks
from .mirror import mirror, reflection
from .plausibility import PlausibleFemur, check_plausible

__all__ = [
    "FemurLandmarks",
    "PlausibleFemur",
    "check_plausible",
    "detect_landmarks",
    "detect_side",
    "fit_sphere",
    "mirror",
    "reflection",
]
