"""Evaluation: initial alignment, target registration error, sensitivity study, statistics.

Layering: may import anatomy, atlas, registration, surface, transforms, io and errors;
never cohort, navigation or cli.
"""

from ..method.alignment import initial_alignment, mirror_transform
from .runner import MeshData, derive_seed, id_key, run_jobs
from .sampling import digitize
from .sensitivity import SensitivityJob, SensitivityStudy, records_frame, sensitivity_study
from .stats import (
    F_TEST_ALPHA,
    T_TEST_ALPHA,
    compare_atlases,
    f_test,
    sensitivity_table,
    summary_table,
    t_test,
)
from .store import ResultStore
from .tre import TRE, TRE_FIELDS, TRE_LABELS, signed_plane_angle_deg, tre

__all__ = [
    "F_TEST_ALPHA",
    "MeshData",
    "ResultStore",
    "SensitivityJob",
    "SensitivityStudy",
    "TRE",
    "TRE_FIELDS",
    "TRE_LABELS",
    "T_TEST_ALPHA",
    "compare_atlases",
    "derive_seed",
    "digitize",
    "f_test",
    "id_key",
    "initial_alignment",
    "mirror_transform",
    "records_frame",
    "run_jobs",
    "sensitivity_study",
    "sensitivity_table",
    "signed_plane_angle_deg",
    "summary_table",
    "t_test",
    "tre",
]
