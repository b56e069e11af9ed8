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
    AFFINE_SCALE_RANGE,
    MODELS,
    RIGID,
    AffineModel,
    Fitter,
    RegistrationModel,
    RigidModel,
    get_model,
)
from .ndt import ndt
from .point_to_plane import PointToPlaneModel, point_to_plane_icp
from .result import RegistrationResult
from .scaled import SCALED, ScaledRigidModel, axis_scales, scaled_rigid_fit

__all__ = [
    "AFFINE",
    "AFFINE_SCALE_RANGE",
    "AffineModel",
    "AffineSolver",
    "Fitter",
    "MODELS",
    "PointToPlaneModel",
    "SCALED",
    "ScaledRigidModel",
    "axis_scales",
    "scaled_rigid_fit",
    "ndt",
    "point_to_plane_icp",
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
