"""Digitization regions: the distal-femur surfaces a surgeon can reach with the stylus.

Regions are selected by name and defined in the anatomical frame of
:meth:`FemurLandmarks.frame` (origin knee centre, y anterior, z proximal), with
``u = side_sign * x`` the *lateral* coordinate so that "lateral" means the same on left
and right femurs. A face belongs to a region when its centroid is within the bounds (mm)
and its outward normal (1-ring smoothed, so MRI staircases behave) points the stated way:

=============================  ==========================================================
region                         bounds (mm, frame) and outward normal
=============================  ==========================================================
``anterior``                   anterior cortex above the trochlea: 30 <= z <= 60,
                               abs(u) <= 25, normal . anterior > 0.5
``patellar_groove``            trochlea: abs(u - u_groove) <= 10, y >= 10, -25 <= z <= 30,
                               normal . anterior > 0.2
``lateral``                    lateral condyle/epicondyle wall: u >= 25, -20 <= z <= 25,
                               abs(y) <= 25, normal . lateral > 0.6
``medial``                     medial wall: the same with u <= -25, normal . medial > 0.6
``posterior_medial_condyle``   within 12 mm of the medial posterior condyle,
                               normal . posterior > 0.6
``posterior_lateral_condyle``  within 12 mm of the lateral posterior condyle,
                               normal . posterior > 0.6
``distal_medial_condyle``      weight-bearing distal face of the medial condyle:
                               u <= -5, -20 <= y < 10, z <= 0, normal . distal > 0.8
``distal_lateral_condyle``     the same on the lateral condyle: u >= 5
=============================  ==========================================================

``ALL_REGIONS`` (the first six) is the published protocol and the default everywhere;
the distal condyle faces are ``EXTRA_REGIONS``, digitized intraoperatively when the knee
is flexed. Every function here accepts any name in ``REGIONS = ALL_REGIONS +
EXTRA_REGIONS``.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from ..errors import KneenavError
from ..surface import Surface
from .detection import _smoothed_normals
from .landmarks import FemurLandmarks

__all__ = [
    "nearest_regions",
    "NEAREST_REGION_MAX_MM",
    "ALL_REGIONS",
    "EXTRA_REGIONS",
    "REGIONS",
    "digitization_points",
    "region_face_mask",
    "region_areas",
]

ALL_REGIONS = (
    "anterior",
    "lateral",
    "medial",
    "patellar_groove",
    "posterior_medial_condyle",
    "posterior_lateral_condyle",
)
#: regions selectable by name but not in the published default set
EXTRA_REGIONS = (
    "distal_medial_condyle",
    "distal_lateral_condyle",
)
#: every region name the functions here accept
REGIONS = ALL_REGIONS + EXTRA_REGIONS

_CACHE: dict = {}


def _cached(surface: Surface, landmarks: FemurLandmarks, what: str, build):
    """``build()`` once per (surface, landmarks) pair and ``what`` (the last pair only)."""
    key = (id(surface), id(landmarks))
    hit = _CACHE.get(key)
    if hit is None or hit[0] is not surface or hit[1] is not landmarks:
        _CACHE.clear()
        hit = _CACHE[key] = (surface, landmarks, {})
    if what not in hit[2]:
        hit[2][what] = build()
    return hit[2][what]


def _face_frame(surface: Surface, landmarks: FemurLandmarks):
    """Face centroids and smoothed face normals in the frame, x replaced by lateral u."""

    def build():
        F = landmarks.frame()
        C = landmarks.to_frame(surface.mesh.triangles_center)
        vn = _smoothed_normals(surface.mesh)
        fn = vn[surface.faces].sum(axis=1)
        fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
        N = fn @ F[:3, :3]
        sgn = np.array([landmarks.side_sign, 1.0, 1.0])
        return C * sgn, N * sgn

    return _cached(surface, landmarks, "face_frame", build)


def region_face_mask(surface: Surface, landmarks: FemurLandmarks, region: str) -> np.ndarray:
    """Boolean mask over ``surface.faces`` of the faces in the named region (module table)."""
    if region not in REGIONS:
        raise KneenavError(
            f"unknown digitization region {region!r}; choose from {', '.join(REGIONS)}"
        )
    C, N = _face_frame(surface, landmarks)
    u, y, z = C[:, 0], C[:, 1], C[:, 2]
    if region == "anterior":
        m = (z >= 30) & (z <= 60) & (np.abs(u) <= 25) & (N[:, 1] > 0.5)
    elif region == "patellar_groove":
        ug = landmarks.side_sign * landmarks.to_frame(landmarks.trochlear_groove[None])[0, 0]
        m = (np.abs(u - ug) <= 10) & (y >= 10) & (z >= -25) & (z <= 30) & (N[:, 1] > 0.2)
    elif region in ("lateral", "medial"):
        s = 1.0 if region == "lateral" else -1.0
        m = (s * u >= 25) & (z >= -20) & (z <= 25) & (np.abs(y) <= 25) & (s * N[:, 0] > 0.6)
    elif region in ("distal_lateral_condyle", "distal_medial_condyle"):
        s = 1.0 if region == "distal_lateral_condyle" else -1.0
        m = (s * u >= 5) & (y >= -20) & (y < 10) & (z <= 0) & (N[:, 2] < -0.8)
    else:
        p = (landmarks.medial_posterior_condyle if region == "posterior_medial_condyle"
             else landmarks.lateral_posterior_condyle)
        d = np.linalg.norm(surface.mesh.triangles_center - p, axis=1)
        m = (d <= 12.0) & (N[:, 1] < -0.6)
    return m


def region_areas(surface: Surface, landmarks: FemurLandmarks, regions=ALL_REGIONS) -> dict:
    """Surface area (mm^2) of each named region."""
    areas = surface.mesh.area_faces
    return {r: float(areas[region_face_mask(surface, landmarks, r)].sum()) for r in regions}


def digitization_points(
    surface: Surface,
    landmarks: FemurLandmarks,
    regions: Iterable[str] = ALL_REGIONS,
    n: int = 500,
    noise_mm: float = 0.0,
    rng: np.random.Generator | None = None,
    all_vertices: bool = False,
    return_labels: bool = False,
):
    """Points a surgeon would digitize on the distal femur (mm, mesh coordinates).

    ``n`` points are split across ``regions`` in proportion to their areas (largest
    remainder rounding) and drawn area-uniformly on those faces. ``all_vertices=True``
    returns every mesh vertex of the regions instead, as the published study did.
    ``noise_mm`` adds isotropic Gaussian noise (that standard deviation per axis).
    ``rng`` (a numpy Generator) is required whenever anything is random. With
    ``return_labels`` also returns the region name of each point.
    """
    regions = tuple(regions)
    if not regions:
        raise KneenavError("no digitization regions selected")
    if not isinstance(surface, Surface):
        raise KneenavError("digitization_points needs a kneenav Surface")
    if (not all_vertices or noise_mm > 0) and not isinstance(rng, np.random.Generator):
        raise KneenavError(
            "pass rng=np.random.default_rng(seed): sampling digitization points is random"
        )
    if noise_mm < 0 or not np.isfinite(noise_mm):
        raise KneenavError(f"noise_mm must be >= 0, got {noise_mm}")
    masks = {r: region_face_mask(surface, landmarks, r) for r in regions}
    empty = [r for r, m in masks.items() if not m.any()]
    if empty:
        raise KneenavError(
            f"digitization region(s) {empty} contain no surface: check that the landmarks "
            "belong to this mesh"
        )
    pts, labels = [], []
    if all_vertices:
        for r, m in masks.items():
            vid = np.unique(surface.faces[m])
            pts.append(surface.vertices[vid])
            labels += [r] * len(vid)
    else:
        if int(n) < len(regions):
            raise KneenavError(f"n={n} points cannot cover {len(regions)} regions")
        areas = surface.mesh.area_faces
        a = np.array([areas[m].sum() for m in masks.values()])
        share = a / a.sum() * int(n)
        k = np.floor(share).astype(int)
        k[np.argsort(share - k)[::-1][: int(n) - k.sum()]] += 1
        for (r, m), kr in zip(masks.items(), k, strict=True):
            if kr:
                pts.append(surface.sample(int(kr), rng, mask_faces=m))
                labels += [r] * int(kr)
    P = np.concatenate(pts, axis=0)
    if noise_mm > 0:
        P = P + rng.normal(scale=noise_mm, size=P.shape)
    return (P, np.array(labels)) if return_labels else P


#: a registered point farther than this (mm) from every region's faces is labelled "other"
NEAREST_REGION_MAX_MM = 15.0


def nearest_regions(points, surface: Surface, landmarks: FemurLandmarks,
                    max_distance_mm: float = NEAREST_REGION_MAX_MM) -> np.ndarray:
    """Digitization region of each point already registered into the atlas frame: the region
    whose faces lie nearest ("other" beyond ``max_distance_mm``). For points that came
    without labels, so the verdict's layout checks (a missing region) still apply."""
    P = np.asarray(points, dtype=float).reshape(-1, 3)

    def build():
        from scipy.spatial import cKDTree

        centres, names = [], []
        for r in REGIONS:
            m = region_face_mask(surface, landmarks, r)
            centres.append(surface.mesh.triangles_center[m])
            names += [r] * int(m.sum())
        return cKDTree(np.vstack(centres)), np.asarray(names, dtype=object)

    tree, names = _cached(surface, landmarks, "region_tree", build)
    d, i = tree.query(P)
    out = names[i]
    out[d > max_distance_mm] = "other"
    return out.astype(str)

