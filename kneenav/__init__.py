"""kneenav: atlas-based surgical navigation of the femur.

Units are millimetres and degrees throughout. Every 4 x 4 transform maps data points
(patient, stylus) into model (atlas) coordinates.
"""

from __future__ import annotations

__version__ = "0.1.0"

from .atlas import Atlas, load_atlas, load_default_atlas
from .errors import KneenavError
from .method import MethodResult, QualityPolicy, Verdict, run_method
from .registration import (
    RegistrationResult,
    affine_fit,
    affine_icp,
    horn,
    register,
    rigid_icp,
)
from .surface import ClosestPoints, Surface

__all__ = [
    "__version__",
    "Atlas",
    "ClosestPoints",
    "KneenavError",
    "MethodResult",
    "QualityPolicy",
    "RegistrationResult",
    "Surface",
    "affine_fit",
    "affine_icp",
    "horn",
    "load_atlas",
    "load_default_atlas",
    "register",
    "rigid_icp",
    "run_method",
    "Verdict",
]
