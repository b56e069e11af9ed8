"""Fitting one fragment's fracture surface onto the other's: starts, NDT, point-to-plane ICP.

Every start (the scanned pose, and the shaft axes aligned turned about the shaft by
:data:`START_ANGLES_DEG`) is carried by NDT (coarse) and point-to-plane ICP (fine) on a
deterministic, spatially uniform subset of the distal fracture surface (one point per
occupied grid cell: a random subset made the outcome depend on the draw). Each candidate is
then refined on *all* fracture points of *both* fragments: a symmetric point-to-plane fit
(distal points to the proximal surface's tangent planes and proximal points to the reduced
distal surface's), pairs within :data:`REFINE_DISTANCE_MM`. A one-sided fit leans towards
whichever face's extraction error it sees; the symmetric one averages the two faces. The
candidate with the best :func:`pose_score` wins; another candidate that scores nearly as
well at a different pose makes the fit *ambiguous*.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from ..errors import KneenavError
from ..registration.icp import MIN_POINTS_EXTENT_MM
from ..registration.models import rigid_plane_update
from ..registration.ndt import ndt
from ..registration.point_to_plane import point_to_plane_icp
from ..registration.result import RegistrationResult
from ..surface import Surface
from ..transforms import apply, invert, rotation_about_axis, rotation_angle_deg

__all__ = ["FRACTURE_NORMAL_DEG", "FRACTURE_DEPTH_MM", "START_ANGLES_DEG", "MAX_POINTS",
           "MAX_NDT_POINTS", "REFINE_DISTANCE_MM", "AMBIGUITY_SCORE", "FractureSurface",
           "Candidate", "FragmentFit", "Refinement", "fracture_surface", "uniform_subsample",
           "pose_score", "refine_symmetric", "register_fragments"]

#: fracture-surface normals lie within this angle of the shaft axis
FRACTURE_NORMAL_DEG = 60.0
#: ... on the last this many mm of the fragment towards the other one
FRACTURE_DEPTH_MM = 30.0
#: start rotations (deg) about the shaft axis tried by the coarse stage
START_ANGLES_DEG = (0.0, -25.0, 25.0)
#: points used by the fine (ICP) and the coarse (NDT) stage of each start
MAX_POINTS = 3000
MAX_NDT_POINTS = 800
#: pairs of the symmetric refinement and of the per-start ICP within this distance (mm)
REFINE_DISTANCE_MM = 1.5
#: a second candidate within this score of the best, at a pose more than 1 mm / 1 deg away
#: (on the distal fracture points), makes the fit ambiguous
AMBIGUITY_SCORE = 0.02


@dataclass(frozen=True, eq=False)
class FractureSurface:
    """One fragment's broken end: points and outward normals (LPS mm) and the shaft axis."""

    points: np.ndarray
    normals: np.ndarray
    axis: np.ndarray  #: unit shaft axis, pointing out of the broken end
    surface: Surface  #: the fracture-surface triangles (exact closest points)


def fracture_surface(mesh: trimesh.Trimesh, towards, *, max_angle_deg=FRACTURE_NORMAL_DEG,
                     depth_mm=FRACTURE_DEPTH_MM, axis=None) -> FractureSurface:
    """The broken end of a fragment's surface that faces the point ``towards`` (mm);
    ``axis``: the fragment's shaft axis (default: its vertices' principal axis)."""
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    c = V.mean(axis=0)
    a = (np.linalg.svd(V - c, full_matrices=False)[2][0] if axis is None
         else np.asarray(axis, float) / np.linalg.norm(axis))
    if (np.asarray(towards) - c) @ a < 0:
        a = -a
    s = (V - c) @ a
    Fn = np.asarray(mesh.face_normals)
    fc = V[F].mean(axis=1)
    keep = ((fc - c) @ a > s.max() - depth_mm) & (Fn @ a > np.cos(np.radians(max_angle_deg)))
    if keep.sum() < 20:
        raise KneenavError(
            "no fracture surface found at the fragment's broken end (fewer than 20 faces "
            f"with normals within {max_angle_deg:g} deg of the shaft axis)"
        )
    sub = Surface(V, F[keep], name="fracture surface", check_units=False)
    used = np.unique(F[keep])
    return FractureSurface(V[used], np.asarray(mesh.vertex_normals)[used], a, sub)


def uniform_subsample(P: np.ndarray, n: int) -> np.ndarray:
    """Indices of at most ``n`` points, one per cell of the coarsest cubic grid that keeps
    that many (the point nearest each cell's centre): deterministic and spatially even."""
    P = np.asarray(P, float)
    if len(P) <= n:
        return np.arange(len(P))
    lo = P.min(axis=0)

    def pick(h: float) -> np.ndarray:
        q = (P - lo) / h
        keys = np.floor(q).astype(np.int64)
        off = np.linalg.norm(q - keys - 0.5, axis=1)
        order = np.lexsort((off, keys[:, 2], keys[:, 1], keys[:, 0]))
        k = keys[order]
        first = np.ones(len(k), bool)
        first[1:] = np.any(k[1:] != k[:-1], axis=1)
        return np.sort(order[first])

    h_lo, h_hi = 0.0, float(np.ptp(P, axis=0).max()) + 1e-9
    for _ in range(40):  # the smallest cell that keeps <= n points
        mid = 0.5 * (h_lo + h_hi)
        if len(pick(mid)) > n:
            h_lo = mid
        else:
            h_hi = mid
    return pick(h_hi)


def _starts(dist: FractureSurface, prox: FractureSurface) -> list[np.ndarray]:
    """Scanned pose, and the shaft axes aligned with the ends together, turned about it."""
    out = [np.eye(4)]
    cd, cp = dist.points.mean(axis=0), prox.points.mean(axis=0)
    a, b = dist.axis, -prox.axis  # reduced: the distal end faces the proximal end
    v = np.cross(a, b)
    ang = np.degrees(np.arctan2(np.linalg.norm(v), a @ b))
    R = rotation_about_axis(v if np.linalg.norm(v) > 1e-9 else [1.0, 0, 0], ang, cd)
    R[:3, 3] += cp - cd
    for deg in START_ANGLES_DEG:
        out.append(rotation_about_axis(b, deg, cp) @ R)
    return out


def pose_score(T: np.ndarray, dist: FractureSurface, prox: FractureSurface) -> float:
    """Share of fracture points on the other fragment's fracture surface (within 1 mm) minus
    the share deep inside it (> 1 mm), averaged over both directions."""
    d1 = prox.surface.signed_distance(apply(T, dist.points))
    d2 = dist.surface.signed_distance(apply(invert(T), prox.points))
    return float(np.mean([np.mean(np.abs(d) < 1.0) - np.mean(d < -1.0) for d in (d1, d2)]))


@dataclass(frozen=True)
class Refinement:
    """The symmetric fit's outcome: inlier RMS (mm), pairs kept in each direction."""

    rms_mm: float
    distal_fraction: float  #: distal fracture points paired with the proximal surface
    proximal_fraction: float  #: proximal fracture points paired with the distal surface
    iterations: int
    converged: bool


def refine_symmetric(T: np.ndarray, dist: FractureSurface, prox: FractureSurface, *,
                     max_distance_mm: float = REFINE_DISTANCE_MM, max_iterations: int = 50,
                     tolerance_mm: float = 5e-3) -> tuple[np.ndarray, Refinement]:
    """Symmetric point-to-plane refinement of ``T`` (distal scanned -> reduced) on all points."""
    P = dist.points[uniform_subsample(dist.points, MAX_POINTS)]
    iq = uniform_subsample(prox.points, MAX_POINTS)
    Q, NQ = prox.points[iq], prox.normals[iq]
    T = np.asarray(T, float)
    converged, it = False, 0
    while it < max_iterations:
        it += 1
        X = apply(T, P)
        c1 = prox.surface.closest(X)
        k1 = c1.distances < max_distance_mm
        c2 = dist.surface.closest(apply(invert(T), Q))  # proximal points vs the distal surface
        k2 = c2.distances < max_distance_mm
        Xs = apply(T, c2.points[k2])  # moving (reduced distal) points of the second direction
        Xa = np.vstack([X[k1], Xs])
        if len(Xa) < 6:
            raise KneenavError("the fracture surfaces do not face each other at this pose")
        Ya = np.vstack([c1.points[k1], Q[k2]])
        Na = np.vstack([c1.normals[k1], NQ[k2]])  # tangent planes of the fixed surface
        D = rigid_plane_update(Xa, Ya, Na)
        if D is None:
            raise KneenavError("the fracture surfaces do not constrain a rigid motion")
        T = D @ T
        if np.abs(apply(D, Xa) - Xa).max() < tolerance_mm:
            converged = True
            break
    X = apply(T, P)
    c1 = prox.surface.closest(X)
    c2 = dist.surface.closest(apply(invert(T), Q))
    d = np.concatenate([c1.distances[c1.distances < max_distance_mm],
                        c2.distances[c2.distances < max_distance_mm]])
    rms = float(np.sqrt(np.mean(d**2))) if len(d) else float("inf")
    return T, Refinement(rms, float(np.mean(c1.distances < max_distance_mm)),
                         float(np.mean(c2.distances < max_distance_mm)), it, converged)


@dataclass(frozen=True, eq=False)
class Candidate:
    """One start's outcome."""

    start: int
    transform: np.ndarray
    score: float
    coarse: RegistrationResult | None
    fine: RegistrationResult | None  #: None for a face under 20 mm (a wedge's): refined only
    refinement: Refinement


@dataclass(frozen=True, eq=False)
class FragmentFit:
    """The chosen candidate, all candidates, and the rivals that make the fit ambiguous."""

    best: Candidate
    candidates: tuple[Candidate, ...]
    rivals: tuple[tuple[int, float, float, float], ...]  #: (start, score, mm, deg) apart
    #: (start, why) of the starts whose fit failed (no candidate for them)
    failed: tuple[tuple[int, str], ...] = ()

    @property
    def scores(self) -> dict[int, float]:
        """Score per start id (a failed start has none)."""
        return {c.start: c.score for c in self.candidates}

    @property
    def ambiguous(self) -> bool:
        return bool(self.rivals)

    def to_dict(self) -> dict:
        """The starts' record for reduction.json: chosen start, scores by start id, failed
        starts with their reasons, ambiguity and its rivals."""
        return {
            "chosen_start": self.best.start,
            "scores": {str(k): v for k, v in self.scores.items()},
            "failed_starts": [dict(start=k, reason=w) for k, w in self.failed],
            "ambiguous": self.ambiguous,
            "rivals": [dict(start=s, score=sc, apart_mm=mm, apart_deg=deg)
                       for s, sc, mm, deg in self.rivals],
        }


def _apart(Ta: np.ndarray, Tb: np.ndarray, P: np.ndarray) -> tuple[float, float]:
    d = np.linalg.norm(apply(Ta, P) - apply(Tb, P), axis=1)
    return float(d.mean()), rotation_angle_deg(Ta @ invert(Tb))


def register_fragments(dist: FractureSurface, prox: FractureSurface, *,
                       coarse: bool = True, starts=None) -> FragmentFit:
    """Distal fracture surface onto the proximal one, from every start (see module doc);
    ``starts``: 4 x 4 start poses instead of the default ones (a wedge's, see
    :mod:`kneenav.fracture.assembly`)."""
    P = dist.points[uniform_subsample(dist.points, MAX_POINTS)]
    P_coarse = P[uniform_subsample(P, MAX_NDT_POINTS)]
    Y = prox.points[uniform_subsample(prox.points, 4 * MAX_POINTS)]
    # ICP refuses a patch under 20 mm (a units check); the symmetric refinement, itself a
    # point-to-plane ICP, carries a small face (a wedge's) alone
    small = float(np.ptp(P, axis=0).max()) < MIN_POINTS_EXTENT_MM
    cands, failed = [], []
    for k, T0 in enumerate(_starts(dist, prox) if starts is None else starts):
        c_res = ndt(P_coarse, Y, init=T0) if coarse else None
        T1 = T0 if c_res is None else c_res.transform
        try:
            f_res = None if small else point_to_plane_icp(
                P, prox.surface, init=T1, max_distance_mm=REFINE_DISTANCE_MM)
            T2, ref = refine_symmetric(T1 if f_res is None else f_res.transform, dist, prox)
        except KneenavError as exc:
            failed.append((k, str(exc)))
            continue
        cands.append(Candidate(k, T2, pose_score(T2, dist, prox), c_res, f_res, ref))
    if not cands:
        why = "; ".join(sorted({w for _, w in failed}))
        raise KneenavError(f"no start pose gave a fit of the fracture surfaces ({why})")
    best = max(cands, key=lambda c: c.score)
    return FragmentFit(best, tuple(cands), rivals_of(best, cands, dist.points), tuple(failed))


def rivals_of(best: Candidate, cands, points: np.ndarray
              ) -> tuple[tuple[int, float, float, float], ...]:
    """(start, score, mm, deg apart) of the candidates other than ``best`` scoring within
    AMBIGUITY_SCORE of it at a pose more than 1 mm / 1 deg away on ``points``; every score
    must be against the same target."""
    rivals = []
    for c in cands:
        if c is best or c.start == best.start or c.score < best.score - AMBIGUITY_SCORE:
            continue
        mm, deg = _apart(c.transform, best.transform, points)
        if mm > 1.0 or deg > 1.0:
            rivals.append((c.start, c.score, mm, deg))
    return tuple(rivals)
