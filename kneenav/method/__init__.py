"""The method, once: landmarks -> initial alignment -> staged registration -> verdict.

:func:`run_method` is what navigation, the studies and the command line call; a
:class:`QualityPolicy` judges every result (:class:`Verdict`); :mod:`.basin` restarts
rigid ICP around the known false minimum. Layering: above registration and anatomy, below
evaluation, cohort, navigation and cli.
"""

from .alignment import (
    DIGITIZED_LANDMARKS,
    check_side,
    digitized_landmarks,
    geometric_side,
    initial_alignment,
    mirror_transform,
)
from .basin import BasinCheck, BasinSearch, check_basin
from .pipeline import AtlasView, MethodResult, Stage, run_method
from .verdict import DEFAULT_POLICY, PROTOCOL_REGIONS, QualityPolicy, RegionQuality, Verdict, assess

__all__ = [
    "AtlasView",
    "BasinCheck",
    "BasinSearch",
    "DEFAULT_POLICY",
    "DIGITIZED_LANDMARKS",
    "MethodResult",
    "PROTOCOL_REGIONS",
    "QualityPolicy",
    "RegionQuality",
    "Stage",
    "Verdict",
    "assess",
    "check_basin",
    "check_side",
    "digitized_landmarks",
    "geometric_side",
    "initial_alignment",
    "mirror_transform",
    "run_method",
]
