"""The anterior bow of the femoral shaft: a periaxial cue a cylinder-like fit lacks.

A piece of diaphysis without the femoral head or the condyles fits another person's atlas
about equally well at any periaxial angle (the closest-point RMS varies by a few percent
over a full turn), and the multi-start can pick a fit turned by 150-180 deg. The shaft's
centre line is curved (the anterior bow, radius ~0.6-2 m): the direction of its curvature,
from the area centroids of planar cross-sections, is the same anatomical direction in every
femur. Measured on the 9 study femurs and the LHDL atlas in their fracture frames (middle
fifth of the bone): -71 to -110 deg, the atlas -95 deg, so a fragment's bow, compared with
the atlas's bow over the same levels, tells its periaxial angle to about 25 deg and rules
out a turned fit.
"""

from __future__ import annotations

import numpy as np
import trimesh

from ..errors import KneenavError
from ..registration import RIGID, icp
from ..surface import Surface
from ..transforms import apply
from .align import SCREEN_TRIM
from .decompose import shortest_turn_deg
from .frame import MIN_CAP_AREA_MM2, section_centroids

__all__ = ["bow_deg", "bow_turn_deg", "bow_checked", "cap_free_window", "diaphysis",
           "MIN_WINDOW_MM", "BOW_TOLERANCE_DEG"]

#: the shortest stretch of full cross-sections whose bow is measured (mm)
MIN_WINDOW_MM = 40.0
#: a fit whose bow is turned by more than this from the atlas's is refused (deg): twice the
#: largest atlas-patient difference measured (25 deg)
BOW_TOLERANCE_DEG = 50.0


def cap_free_window(mesh: trimesh.Trimesh, margin_mm: float = 3.0) -> tuple[float, float]:
    """(z_lo, z_hi) between the piece's planar caps (fracture and field-of-view cuts, any
    coplanar patch of at least ``MIN_CAP_AREA_MM2``), where every z section is a full one."""
    z = mesh.vertices[:, 2]
    lo, hi = float(z.min()), float(z.max())
    mid = 0.5 * (lo + hi)
    for f, a in zip(mesh.facets, mesh.facets_area, strict=True):
        if a < MIN_CAP_AREA_MM2:
            continue
        fz = z[mesh.faces[f]]
        if fz.mean() < mid:
            lo = max(lo, float(fz.max()))
        else:
            hi = min(hi, float(fz.min()))
    return lo + margin_mm, hi - margin_mm


def bow_deg(mesh, z_lo: float, z_hi: float, n: int = 10) -> float | None:
    """Direction (deg, atan2(y, x) in the mesh's frame, z along the shaft) of the centre
    line's curvature between two levels; None when the stretch is too short."""
    if z_hi - z_lo < MIN_WINDOW_MM:
        return None
    zs = np.linspace(z_lo, z_hi, n)
    c = section_centroids(mesh, [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], zs)
    ax = np.polyfit(zs, c[:, 0], 2)[0]
    ay = np.polyfit(zs, c[:, 1], 2)[0]
    return float(np.degrees(np.arctan2(ay, ax)))


def bow_turn_deg(piece: trimesh.Trimesh, T: np.ndarray, atlas_mesh,
                 z_range: tuple[float, float]) -> float | None:
    """How far (deg, in (-180, 180]) a piece placed in the atlas frame by ``T`` has its bow
    turned about the shaft from the atlas's bow over the same levels (clipped to
    ``z_range``, the atlas's diaphysis); None when too short a stretch is seen."""
    m = piece.copy()
    m.apply_transform(T)
    lo, hi = cap_free_window(m)
    lo, hi = max(lo, z_range[0]), min(hi, z_range[1])
    try:
        b_piece = bow_deg(m, lo, hi)
        b_atlas = bow_deg(atlas_mesh, lo, hi)
    except KneenavError:  # a level where a plane misses the piece: no bow measured
        return None
    if b_piece is None or b_atlas is None:
        return None
    return float(shortest_turn_deg(b_piece - b_atlas))


def diaphysis(surface: Surface) -> tuple[float, float]:
    """The atlas's diaphysis (frame z, mm): 25-70 % of its length from the knee, where the
    bow is shaft curvature rather than trochanters or condyles."""
    z_lo, z_hi = surface.bounds[:, 2]
    L = z_hi - z_lo
    return float(z_lo + 0.25 * L), float(z_hi - 0.3 * L)


def _turned(T: np.ndarray, centre, deg: float) -> np.ndarray:
    """``T`` followed by a turn of ``deg`` about the frame z axis through ``centre``."""
    a = np.radians(deg)
    R = np.eye(4)
    R[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    c = np.eye(4)
    c[:3, 3] = centre
    ci = np.eye(4)
    ci[:3, 3] = -np.asarray(centre)
    return c @ R @ ci @ T


def bow_checked(candidates, piece: trimesh.Trimesh, points: np.ndarray, surface: Surface,
                z_range: tuple[float, float], keep: int = 3) -> tuple[list, bool]:
    """Rigid fits of a shaft piece ``[(result, start), ...]`` (lowest RMS first) re-ranked by
    the bow: a fit turned by more than ``BOW_TOLERANCE_DEG`` from the atlas's bow is also
    tried turned back by that much (trimmed rigid ICP), and fits whose bow agrees come
    first, by RMS, then those whose bow could not be measured. Returns the best ``keep``
    and whether the first one's bow does not contradict the atlas's."""
    scored, seen = [], []
    for r, st in candidates:
        d = bow_turn_deg(piece, r.transform, surface.mesh, z_range)
        scored.append((d, r, st))
        if d is not None and abs(d) > BOW_TOLERANCE_DEG:
            init = _turned(r.transform, apply(r.transform, points).mean(axis=0), -d)
            try:
                r2 = icp(points, surface, init=init, model=RIGID, max_iterations=60,
                         trim_fraction=SCREEN_TRIM, tolerance=1e-6)
            except KneenavError:
                continue
            scored.append((bow_turn_deg(piece, r2.transform, surface.mesh, z_range), r2, st))
    out = []
    for d, r, st in sorted(scored, key=lambda x: (_rank(x[0]), x[1].rms)):
        if any(_same(r.transform, q) for q in seen):
            continue
        seen.append(r.transform)
        out.append((d, r, st))
    return [(r, st) for _, r, st in out[:keep]], _rank(out[0][0]) < 2


def _rank(d) -> int:
    """0: the bow agrees with the atlas's; 1: not measured; 2: turned away from it."""
    return 1 if d is None else int(abs(d) > BOW_TOLERANCE_DEG) * 2


def _same(Ta, Tb, mm: float = 1.0, deg: float = 2.0) -> bool:
    R = Ta[:3, :3] @ Tb[:3, :3].T
    ang = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    return ang < deg and np.linalg.norm(Ta[:3, 3] - Tb[:3, 3]) < mm
