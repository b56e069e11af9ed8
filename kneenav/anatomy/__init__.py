"""Femoral anatomy: landmarks, axes, planes, automatic detection, digitization regions."""

from .landmarks import FemurLandmarks

__all__ = ["FemurLandmarks"]
