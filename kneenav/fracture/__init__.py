"""Femoral shaft fractures: virtual fractures with ground truth and the 6-DOF malalignment
of the distal fragment from one scan, by atlas registration (Crookshank et al. 2014)."""

from .decompose import DOF, LABELS, TOLERANCES, Malalignment, decompose, displacement
from .frame import fracture_frame
from .simulate import FractureCase, load_case, simulate_fracture

__all__ = [
    "DOF",
    "LABELS",
    "TOLERANCES",
    "FractureCase",
    "Malalignment",
    "decompose",
    "displacement",
    "fracture_frame",
    "load_case",
    "simulate_fracture",
]
