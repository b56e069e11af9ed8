"""Digitization points on a patient femur: the method's regions, with a documented fallback."""

from __future__ import annotations

import warnings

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

    Uses :func:`kneenav.anatomy.regions.digitization_points`. Where that module is not
    installed, falls back (with a warning) to area-uniform samples of the distal femur:
    every triangle whose centroid lies between 30 mm distal and 60 mm proximal of the
    knee centre along the mechanical axis (all of its vertices when ``all_vertices``).
    """
    rng = np.random.default_rng() if rng is None else rng
    try:
        from ..anatomy.regions import digitization_points
    except ImportError:
        digitization_points = None
    if digitization_points is not None:
        kw = {} if regions is None else {"regions": regions}
        return np.asarray(
            digitization_points(surface, landmarks, n=n, noise_mm=noise_mm, rng=rng,
                                all_vertices=all_vertices, **kw),
            dtype=float,
        )
    warnings.warn(
        "kneenav.anatomy.regions is not available: sampling the whole distal femur instead "
        "of the published digitization regions",
        RuntimeWarning,
        stacklevel=2,
    )
    zc = landmarks.to_frame(surface.vertices[surface.faces].mean(axis=1))[:, 2]
    mask = (zc > -30.0) & (zc < 60.0)
    if all_vertices:
        P = surface.vertices[np.unique(surface.faces[mask])]
    else:
        P = surface.sample(n, rng, mask)
    if noise_mm > 0:
        P = P + rng.normal(scale=noise_mm, size=P.shape)
    return P
