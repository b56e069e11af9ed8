"""Automatic initial alignment and multi-start registration of a fragment to an atlas part.

No manual step: the fragment's principal (long) axis is laid along the atlas's shaft axis
(pointing away from the other fragment, which lies distal to a proximal fragment and
proximal to a distal one), its centroid on the centroid of the atlas slab of the same
length at each candidate level (the femoral head or the condyles when the fragment reaches
the end of the bone, else along the diaphysis), and turned about the shaft at evenly spaced
periaxial angles, which a near-cylindrical shaft leaves ambiguous. Every start is screened
by a short trimmed rigid ICP on few points; the best are refined; the lowest RMS wins.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import trimesh

from ..errors import KneenavError
from ..registration import RIGID, RegistrationResult, icp
from ..surface import Surface
from ..transforms import apply
from .frame import MIN_CAP_AREA_MM2

__all__ = ["Start", "principal_axes", "starts", "multistart", "crop", "sample", "reaches_end",
           "coarse", "far_end_cut", "settled", "face_samples"]

#: trimmed fraction kept while the fracture surfaces are not yet known
SCREEN_TRIM = 0.8
#: the fits' point-to-plane steps follow the closest-point directions
#: (:func:`kneenav.registration.icp.closest_normals`): on a faceted atlas the face normals'
#: steps raise the RMS near the optimum and the fit creeps to its cap
FIT_NORMALS = "closest"


@dataclass(frozen=True)
class Start:
    transform: np.ndarray  # fragment -> atlas part, rigid
    level_mm: float  # atlas z of the slab centre
    periaxial_deg: float


#: a piece's samples are spread out of this many times as many area-uniform draws
CANDIDATES_PER_SAMPLE = 10


def sample(mesh: trimesh.Trimesh, n: int, rng: np.random.Generator, faces=None) -> np.ndarray:
    """``n`` evenly spread points on a piece (optionally only on the faces in the mask):
    farthest-point sampling (fpsample) of ``CANDIDATES_PER_SAMPLE * n`` area-uniform draws,
    in farthest-point order, so any leading subset is spread over the whole piece too. Against
    another person's atlas the fit is a sum of systematic residuals, and n i.i.d. draws made
    it move with the draw (up to 1.4 mm); spread samples move it 2-7x less."""
    import fpsample

    m = mesh if faces is None else mesh.submesh([np.flatnonzero(faces)], append=True)
    if len(m.faces) == 0:
        raise KneenavError("the fragment has no bone surface left to register")
    pts, _ = trimesh.sample.sample_surface(m, CANDIDATES_PER_SAMPLE * n,
                                           seed=int(rng.integers(2**31)))
    pts = np.ascontiguousarray(pts, dtype=float)
    idx = fpsample.fps_sampling(pts, n, start_idx=0)
    return pts[np.asarray(idx, dtype=np.intp)]


def face_samples(mesh: trimesh.Trimesh, faces=None) -> tuple[np.ndarray, np.ndarray]:
    """Every face centre of a piece (optionally only the faces in the mask) and its area:
    weighted by area, a fit to them is a fit to the whole surface (midpoint rule), the
    same for every run, instead of to one draw of samples."""
    keep = np.ones(len(mesh.faces), bool) if faces is None else np.asarray(faces, bool)
    area = np.asarray(mesh.area_faces)[keep]
    if len(area) < 4 or area.sum() <= 0:
        raise KneenavError("the fragment has no bone surface left to register")
    return np.ascontiguousarray(mesh.triangles_center[keep], dtype=float), area


def principal_axes(points: np.ndarray, away_from) -> tuple[np.ndarray, np.ndarray]:
    """(centroid, 3 x 3 axes as rows, long axis first) with the long axis pointing away
    from ``away_from`` (the other fragment's centroid)."""
    c = points.mean(axis=0)
    _, _, Vt = np.linalg.svd(points - c, full_matrices=False)
    if (np.asarray(away_from, float) - c) @ Vt[0] > 0:
        Vt[0] = -Vt[0]
    Vt[2] = np.cross(Vt[0], Vt[1])
    return c, Vt


def reaches_end(points: np.ndarray, away_from, ratio: float = 1.5) -> bool:
    """True when the fragment's far end is an epiphysis (femoral head and trochanters, or
    the condyles): at least ``ratio`` times as wide as its end at the fracture (shaft)."""
    c, ax = principal_axes(points, away_from)
    q = (points - c) @ ax.T
    u = (q[:, 0] - q[:, 0].min()) / max(np.ptp(q[:, 0]), 1e-9)

    def width(sel):
        return float(np.ptp(q[sel][:, 1:], axis=0).max()) if sel.sum() > 5 else 0.0

    near = width(u < 0.15)  # the shaft at the fracture
    return near > 0 and width(u > 0.85) > ratio * near


def far_end_cut(mesh: trimesh.Trimesh, away_from) -> bool:
    """True when the fragment's far end is a planar cut (the edge of the field of view),
    not an epiphysis: a large coplanar patch in its far 15 %."""
    V = np.asarray(mesh.vertices)
    c = V.mean(axis=0)
    e = np.linalg.svd(V - c, full_matrices=False)[2][0]
    if (np.asarray(away_from) - c) @ e > 0:
        e = -e
    u = (V - c) @ e
    lim = u.max() - 0.15 * np.ptp(u)
    for f, a in zip(mesh.facets, mesh.facets_area, strict=True):
        if a >= MIN_CAP_AREA_MM2 and ((mesh.triangles_center[f] - c) @ e).mean() > lim:
            return True
    return False


def crop(surface: Surface, z_lo: float, z_hi: float, name: str = "atlas part") -> Surface:
    """The faces of a surface (in the fracture frame) lying between two z levels."""
    z = surface.vertices[surface.faces][:, :, 2]
    keep = (z.max(axis=1) >= z_lo) & (z.min(axis=1) <= z_hi)
    if keep.sum() < 100:
        raise KneenavError(f"the atlas has no surface between z = {z_lo:.0f} and {z_hi:.0f} mm: "
                           "the fragment does not overlap it")
    used = np.unique(surface.faces[keep])
    remap = np.full(len(surface.vertices), -1)
    remap[used] = np.arange(len(used))
    return Surface(surface.vertices[used], remap[surface.faces[keep]], name=name,
                   check_units=False)


def starts(points: np.ndarray, away_from, atlas_points: np.ndarray, levels, n_angles: int,
           proximal_up: bool) -> list[Start]:
    """Candidate rigid starts: long axis along z (+z toward the fragment's far end when
    ``proximal_up``), centroid on the atlas slab centroid at each level, n periaxial turns."""
    c, ax = principal_axes(points, away_from)
    u = (points - c) @ ax[0]
    length = float(np.ptp(u))
    za = atlas_points[:, 2]
    out = []
    for level in levels:
        slab = atlas_points[np.abs(za - level) <= length / 2]
        if len(slab) < 10:
            continue
        target = slab.mean(axis=0)
        for k in range(n_angles):
            phi = 2 * np.pi * k / n_angles
            e1 = ax[0] if proximal_up else -ax[0]
            e2 = np.cos(phi) * ax[1] + np.sin(phi) * ax[2]
            e3 = np.cross(e1, e2)
            R = np.vstack([e2, e3, e1])  # e1 -> z, e2 -> x
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = target - R @ c
            out.append(Start(T, float(level), float(np.degrees(phi))))
    if not out:
        raise KneenavError("no candidate start pose: the fragment is longer than the atlas")
    return out


def coarse(surface: Surface, faces: int = 3000) -> Surface:
    """A decimated copy of a surface for screening starts (fast-simplification)."""
    import fast_simplification

    if len(surface.faces) <= faces:
        return surface
    V, F = fast_simplification.simplify(surface.vertices, surface.faces,
                                        1.0 - faces / len(surface.faces))
    return Surface(V, F, name=surface.name + " (coarse)", check_units=False,
                   drop_degenerate=True)


def multistart(points_screen: np.ndarray, points: np.ndarray, surface: Surface,
               candidates: list[Start], keep: int = 3,
               screen_surface: Surface | None = None,
               final: int | None = None) -> list[tuple[RegistrationResult, Start]]:
    """Screen every start with a short rigid ICP (on ``screen_surface``, a coarse copy,
    when given), refine the best ``keep`` with trimmed rigid ICP on ``surface`` on half of
    ``points``, and the best ``final`` of those (default all) on all of them. Returns the
    ``final`` refined (rigid result on ``points``, start) pairs, lowest trimmed RMS first."""
    screened = []
    S = surface if screen_surface is None else screen_surface
    for st in candidates:
        try:
            r = icp(points_screen, S, init=st.transform, model=RIGID, max_iterations=12,
                    trim_fraction=SCREEN_TRIM, tolerance=1e-4)
        except KneenavError:
            continue
        screened.append((r.rms, r, st))
    if not screened:
        raise KneenavError("every automatic start failed to register the fragment")
    screened.sort(key=lambda x: x[0])
    half = points[: max(len(points) // 2, 50)]
    refined = []
    for _, r, st in screened[:keep]:
        ref = icp(half, surface, init=r.transform, model=RIGID, max_iterations=60,
                  trim_fraction=SCREEN_TRIM, tolerance=1e-5)
        refined.append((ref, st))
    refined.sort(key=lambda x: x[0].rms)
    out = []
    for r, st in refined[: keep if final is None else final]:
        out.append((icp(points, surface, init=r.transform, model=RIGID, max_iterations=60,
                        trim_fraction=SCREEN_TRIM, tolerance=1e-6), st))
    out.sort(key=lambda x: x[0].rms)
    return out


def rms_on(surface: Surface, T, points) -> float:
    sq, _, _ = surface.closest_raw(np.ascontiguousarray(apply(T, points)))
    return float(np.sqrt(np.mean(sq)))


#: a fit stopped at its iteration cap has settled when this many more iterations ...
SETTLE_ITERATIONS = 50
#: ... move its points by less than this (RMS, mm)
SETTLE_MM = 0.02


def settled(res, points, surface, model, weights=None):
    """A fit stopped at its cap, continued ``SETTLE_ITERATIONS``: converged when the pose
    then moves the points by less than ``SETTLE_MM`` (the RMS still falls by ~1e-6 mm a
    step, above a 1e-9 relative tolerance); else still creeping along a valley, and
    returned as not converged. The continuation composes with the pose, so this is only
    for rigid fits, fits with one isotropic scale and scaled fits composed ``about`` a
    fixed pose (:class:`~kneenav.registration.scaled.ScaledRigidModel`)."""
    if res.converged:
        return res
    more = icp(points, surface, init=res.transform, model=model, weights=weights,
               normals=FIT_NORMALS,
               max_iterations=SETTLE_ITERATIONS, tolerance=1e-9)
    d = apply(more.transform, points) - apply(res.transform, points)
    moved = float(np.sqrt(np.mean(np.sum(d * d, axis=1))))
    return replace(res, transform=more.transform, rms=more.rms,
                   converged=more.converged or moved < SETTLE_MM)
