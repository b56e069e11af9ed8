"""Digitization points on a patient femur: the method's regions with the study defaults."""

from __future__ import annotations

import numpy as np

from ..anatomy.landmarks import FemurLandmarks
from ..surface import Surface

__all__ = ["digitize", "DEFAULT_REGIONS"]

#: None: the anatomy module's default regions (anterior, lateral, medial, patellar groove,
#: small posterior condyle patches), as published
DEFAULT_REGIONS = None


def digitize(
    surface: Surface,
    landmarks: FemurLandmarks,
    n: int = 1000,
    rng: np.random.Generator | None = None,
    *,
    regions=DEFAULT_REGIONS,
    noise_mm: float = 0.0,
    all_vertices: bool = False,
) -> np.ndarray:
    """N x 3 digitized points (mm, patient coordinates) on the method's distal regions.

    :func:`kneenav.anatomy.regions.digitization_points` with the study defaults;
    ``rng`` is required unless every region vertex is taken without noise.
    """
    from ..anatomy.regions import digitization_points

    kw = {} if regions is None else {"regions": regions}
    return np.asarray(
        digitization_points(surface, landmarks, n=n, noise_mm=noise_mm, rng=rng,
                            all_vertices=all_vertices, **kw),
        dtype=float,
    )
