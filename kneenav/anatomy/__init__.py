"""Femoral anatomy: landmarks, axes, planes, automatic detection, digitization regions."""

from .detection import detect_landmarks, detect_side, fit_sphere
from .landmarks import FemurLandmarks
from .mirror import mirror, reflection

__all__ = [
    "FemurLandmarks",
    "detect_landmarks",
    "detect_side",
    "fit_sphere",
    "mirror",
    "reflection",
]
