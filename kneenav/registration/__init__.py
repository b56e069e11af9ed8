"""Registration of digitized points to a surface: Horn, affine QR, rigid and affine ICP.

Knows nothing of anatomy: it works on points and a Surface only.
"""

from .affine import AffineSolver, affine_fit
from .horn import horn
from .icp import DEFAULT_MAX_ITERATIONS, DEFAULT_TOLERANCE, affine_icp, register, rigid_icp
from .result import RegistrationResult

__all__ = [
    "AffineSolver",
    "DEFAULT_MAX_ITERATIONS",
    "DEFAULT_TOLERANCE",
    "RegistrationResult",
    "affine_fit",
    "affine_icp",
    "horn",
    "register",
    "rigid_icp",
]
