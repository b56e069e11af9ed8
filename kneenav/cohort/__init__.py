"""Cohorts: synthetic femurs with ground-truth landmarks, manifests, cohort studies.

Layering: may import evaluation and below; never navigation or cli.
"""

from .reference import reference_landmarks

__all__ = ["reference_landmarks"]
