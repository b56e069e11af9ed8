"""Cohorts: synthetic femurs with ground-truth landmarks, manifests, cohort studies.

Layering: may import evaluation and below; never navigation or cli.
"""

from .bases import atlas_bone_patients, exclusion_note, femurs_dir, mesh_identity
from .folder import cohort_info, synthetic_manifest, write_cohort
from .manifest import ManifestEntry, read_manifest
from .runner import (
    AtlasData,
    CohortJob,
    CohortStudy,
    PatientAtlasStudy,
    cohort_study,
    load_entry,
    patient_as_atlas_study,
)
from .synthetic import (
    FEMURS,
    PARAMETER_SD,
    SyntheticFemur,
    base_femurs,
    deform_landmarks,
    deform_points,
    draw_parameters,
    synthetic_cohort,
)

__all__ = [
    "AtlasData",
    "CohortJob",
    "FEMURS",
    "CohortStudy",
    "ManifestEntry",
    "PARAMETER_SD",
    "PatientAtlasStudy",
    "SyntheticFemur",
    "atlas_bone_patients",
    "base_femurs",
    "cohort_info",
    "exclusion_note",
    "femurs_dir",
    "mesh_identity",
    "cohort_study",
    "deform_landmarks",
    "deform_points",
    "draw_parameters",
    "load_entry",
    "patient_as_atlas_study",
    "read_manifest",
    "synthetic_cohort",
    "synthetic_manifest",
    "write_cohort",
]
