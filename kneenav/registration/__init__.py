"""Registration of digitized points to a surface: Horn, affine QR, ICP with swappable models.

Knows nothing of anatomy: it works on points and a Surface only.
"""

from .affine import AffineSolver, affine_fit
from .horn import horn
from .icp import (
    DEFAULT_MAX_ITERATIONS,
    DEFAULT_TOLERANCE,
    affine_icp,
    icp,
    next_stage,
    register,
    rigid_icp,
)
from .models import (
    AFFINE,
    MODELS,
    RIGID,
    AffineModel,
    Fitter,
    RegistrationModel,
    RigidModel,
    get_model,
)
from .result import RegistrationResult

__all__ = [
    "AFFINE",
    "AffineModel",
    "AffineSolver",
    "Fitter",
    "MODELS",
    "RIGID",
    "RegistrationModel",
    "RigidModel",
    "get_model",
    "icp",
    "next_stage",
    "DEFAULT_MAX_ITERATIONS",
    "DEFAULT_TOLERANCE",
    "RegistrationResult",
    "affine_fit",
    "affine_icp",
    "horn",
    "register",
    "rigid_icp",
]
