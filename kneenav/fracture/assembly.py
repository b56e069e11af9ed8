"""Three-fragment (wedge, butterfly) fractures: the wedge onto the proximal fragment, then
the distal fragment onto both.

A wedge is the third main fragment, the smallest of the three: a piece of cortex broken out
between the two main fragments, with one broken face meeting the proximal fragment and one
meeting the distal. Its faces are told apart by their normals: those within
:data:`~kneenav.fracture.fracture_fit.FRACTURE_NORMAL_DEG` of the shaft axis pointing to the
hip face the proximal fragment, those pointing to the knee face the distal one (the shaft
axis is the proximal fragment's: a butterfly turns by a few degrees, not tens).

Sequential assembly: (1) the wedge's proximal-facing face is fitted to the proximal
fracture surface as the distal fragment is in a two-fragment fracture (NDT and
point-to-plane ICP from several starts, symmetric refinement, pairs within 1.5 mm), from the
scanned pose and from poses moved towards the shaft (a butterfly is pushed out of it);
(2) the distal fragment's fracture surface is fitted to the union of the proximal fracture
surface and the reduced wedge's distal-facing face, with the two-fragment chain's starts.
(3) A joint refinement alternates the symmetric fits: the wedge's two faces against the
proximal face and the reduced distal face, the distal face against the proximal face and the
reduced wedge, until neither moves. The wedge's distal-facing face meeting the reduced
distal fragment is a check the first fit never saw (see
:mod:`kneenav.fracture.reduction_verdict`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import trimesh

from ..errors import KneenavError
from ..surface import Surface
from ..transforms import apply, invert
from .fracture_fit import (
    FRACTURE_NORMAL_DEG,
    REFINE_DISTANCE_MM,
    FractureSurface,
    FragmentFit,
    Refinement,
    fracture_surface,
    pose_score,
    refine_symmetric,
    register_fragments,
    rivals_of,
)

__all__ = ["WEDGE_SHIFTS_MM", "MIN_WEDGE_FACES", "WedgeFit", "shaft_axis", "hipward_axis",
           "main_faces",
           "wedge_faces", "merge_faces", "wedge_starts", "fit_wedge", "joint_refine",
           "face_meeting", "assemble"]

#: wedge starts: the scanned pose and moved this far (mm) towards the shaft axis
WEDGE_SHIFTS_MM = (0.0, 3.0, 6.0)
#: a wedge face with fewer triangles than this cannot be registered
MIN_WEDGE_FACES = 20


@dataclass(frozen=True, eq=False)
class WedgeFit:
    """The wedge's planned reduction (scanned -> reduced pose, LPS mm) and its fits."""

    label: int
    transform: np.ndarray
    fit: FragmentFit  #: the wedge's proximal-facing face onto the proximal fracture surface
    to_proximal: FractureSurface  #: the wedge's faces, scanned pose
    to_distal: FractureSurface
    #: share of the wedge's proximal-facing face within 1.5 mm of the proximal fracture
    #: surface at the planned pose, and their RMS (mm)
    proximal_meeting: float = 0.0
    proximal_rms_mm: float = float("inf")
    #: the same for its distal-facing face against the reduced distal fracture surface
    distal_meeting: float = 0.0
    distal_rms_mm: float = float("inf")
    joint: Refinement | None = None  #: the wedge's last joint refinement (both faces)

    def to_dict(self) -> dict:
        j = self.joint
        return {
            "fragment": self.label,
            "transform": self.transform.tolist(),
            "convention": "carries the wedge fragment from its scanned pose to its reduced "
                          "pose; CT patient coordinates (LPS, mm)",
            "proximal_face_meeting": self.proximal_meeting,
            "proximal_face_rms_mm": self.proximal_rms_mm,
            "distal_face_meeting": self.distal_meeting,
            "distal_face_rms_mm": self.distal_rms_mm,
            "joint_rms_mm": None if j is None else j.rms_mm,
            "joint_overlap": None if j is None else j.distal_fraction,
            **self.fit.to_dict(),
        }

    @property
    def points(self) -> np.ndarray:
        """All fracture points of the wedge, scanned pose."""
        return np.vstack([self.to_proximal.points, self.to_distal.points])


def shaft_axis(mesh: trimesh.Trimesh, inits, *, iterations: int = 5,
               side_deg: float = 30.0) -> np.ndarray:
    """A fragment's shaft axis from its cortex: the direction its side faces' normals (those
    within ``side_deg`` of perpendicular to it) are most nearly perpendicular to (least
    eigenvector of their area-weighted normal tensor), iterated from each of ``inits``; the
    one with the most side area wins. A short, wide fragment of a cropped scan fools the
    principal axis of its vertices by 10-70 deg; this stays within ~8 deg."""
    N, A = np.asarray(mesh.face_normals), np.asarray(mesh.area_faces)
    s = np.sin(np.radians(side_deg))
    best, best_share = None, -1.0
    for a in inits:
        a = np.asarray(a, float) / np.linalg.norm(a)
        for _ in range(iterations):
            k = np.abs(N @ a) < s
            if k.sum() < 3:
                break
            a = np.linalg.eigh((N[k] * A[k, None]).T @ N[k])[1][:, 0]
        share = float(A[np.abs(N @ a) < s].sum() / A.sum())
        if share > best_share:
            best, best_share = a, share
    return best


def _face(mesh: trimesh.Trimesh, keep: np.ndarray, axis: np.ndarray) -> FractureSurface:
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    used = np.unique(F[keep])
    sub = Surface(V, F[keep], name="wedge fracture surface", check_units=False)
    return FractureSurface(V[used], np.asarray(mesh.vertex_normals)[used], axis, sub)


def wedge_faces(mesh: trimesh.Trimesh, up, *, max_angle_deg: float = FRACTURE_NORMAL_DEG
                ) -> tuple[FractureSurface, FractureSurface]:
    """(proximal-facing, distal-facing) broken faces of a wedge; ``up``: the shaft axis
    towards the hip (unit)."""
    up = np.asarray(up, float) / np.linalg.norm(up)
    cos = np.cos(np.radians(max_angle_deg))
    dots = np.asarray(mesh.face_normals) @ up
    faces = []
    for sign in (1.0, -1.0):
        keep = sign * dots > cos
        if keep.sum() < MIN_WEDGE_FACES:
            side = "proximal" if sign > 0 else "distal"
            raise KneenavError(
                f"the wedge fragment has no {side}-facing fracture surface to register "
                f"(fewer than {MIN_WEDGE_FACES} faces with normals within {max_angle_deg:g} deg "
                "of the shaft axis): too small or too turned for the planner to place (a limit "
                "of the planner, not a mistake in the CT); try another --threshold, at which "
                "the wedge may merge with a main fragment, or in Python give "
                "reduce_fracture(fragments=...) the two main pieces")
        faces.append(_face(mesh, keep, sign * up))
    return faces[0], faces[1]


def merge_faces(a: FractureSurface, b: FractureSurface, T_b=None) -> FractureSurface:
    """One fracture surface of ``a`` and ``b`` placed by ``T_b`` (``a``'s axis kept)."""
    T = np.eye(4) if T_b is None else np.asarray(T_b, float)
    R = T[:3, :3]
    V = np.vstack([a.surface.vertices, apply(T, b.surface.vertices)])
    F = np.vstack([a.surface.faces, b.surface.faces + len(a.surface.vertices)])
    return FractureSurface(np.vstack([a.points, apply(T, b.points)]),
                           np.vstack([a.normals, b.normals @ R.T]), a.axis,
                           Surface(V, F, name="fracture surfaces", check_units=False))


def wedge_starts(wedge: FractureSurface, prox: FractureSurface,
                 shifts_mm=WEDGE_SHIFTS_MM) -> list[np.ndarray]:
    """The scanned pose and the wedge moved towards the proximal shaft axis."""
    c = wedge.points.mean(axis=0)
    p, a = prox.points.mean(axis=0), prox.axis
    r = (c - p) - ((c - p) @ a) * a  # the wedge's offset from the shaft axis
    n = np.linalg.norm(r)
    out = []
    for s in shifts_mm:
        T = np.eye(4)
        if n > 1e-6:
            T[:3, 3] = -min(s, n) * r / n
        out.append(T)
    return out


def face_meeting(T: np.ndarray, moving: FractureSurface, fixed: FractureSurface,
                 max_distance_mm: float = REFINE_DISTANCE_MM) -> tuple[float, float]:
    """(share of ``moving``'s points placed by T within the distance of ``fixed``, their RMS)."""
    d = fixed.surface.closest(apply(T, moving.points)).distances
    k = d < max_distance_mm
    return float(k.mean()), float(np.sqrt(np.mean(d[k] ** 2))) if k.any() else float("inf")


def fit_wedge(mesh: trimesh.Trimesh, label: int, prox: FractureSurface, *,
              coarse: bool = True) -> WedgeFit:
    """The wedge fragment's mesh (scanned) onto the proximal fracture surface ``prox``."""
    up_face, down_face = wedge_faces(mesh, -prox.axis)
    try:
        fit = register_fragments(up_face, prox, coarse=coarse,
                                 starts=wedge_starts(up_face, prox))
    except KneenavError as exc:
        raise KneenavError(
            f"the wedge fragment ({label}) could not be fitted to the proximal fragment: "
            f"{exc} (a limit of the planner, not a mistake in the CT); check the scan by "
            "eye, try another --threshold, or in Python give reduce_fracture(fragments=...) "
            "the two main pieces") from exc
    return WedgeFit(label, fit.best.transform, fit, up_face, down_face)


def joint_refine(wedge: WedgeFit, T_dist: np.ndarray, dist: FractureSurface,
                 prox: FractureSurface, *, rounds: int = 4, tolerance_mm: float = 0.01
                 ) -> tuple[WedgeFit, np.ndarray, Refinement]:
    """Alternate symmetric refinements of the wedge (both faces, against the proximal face
    and the reduced distal face) and of the distal fragment (against the proximal face and
    the reduced wedge) until neither moves by ``tolerance_mm``.
    Returns the wedge, the distal transform and the distal refinement."""
    Tw, Td = wedge.transform, np.asarray(T_dist, float)
    both = merge_faces(wedge.to_proximal, wedge.to_distal)
    ref_w = ref_d = None
    for _ in range(rounds):
        target_w = merge_faces(prox, dist, Td)
        Tw2, ref_w = refine_symmetric(Tw, both, target_w)
        target_d = merge_faces(prox, wedge.to_distal, Tw2)
        Td2, ref_d = refine_symmetric(Td, dist, target_d)
        moved = max(np.abs(apply(Tw2, both.points) - apply(Tw, both.points)).max(),
                    np.abs(apply(Td2, dist.points) - apply(Td, dist.points)).max())
        Tw, Td = Tw2, Td2
        if moved < tolerance_mm:
            break
    pm, prms = face_meeting(Tw, wedge.to_proximal, prox)
    dm, drms = face_meeting(invert(Td) @ Tw, wedge.to_distal, dist)
    out = WedgeFit(wedge.label, Tw, wedge.fit, wedge.to_proximal, wedge.to_distal, pm, prms,
                   dm, drms, ref_w)
    return out, Td, ref_d


def _principal(mesh: trimesh.Trimesh) -> np.ndarray:
    V = np.asarray(mesh.vertices)
    return np.linalg.svd(V - V.mean(axis=0), full_matrices=False)[2][0]


def hipward_axis(proximal: trimesh.Trimesh, distal: trimesh.Trimesh) -> np.ndarray:
    """The proximal fragment's :func:`shaft_axis` (its cortex's), unit, pointing from the
    distal fragment towards the hip: the anatomical frame's z."""
    a = shaft_axis(proximal, [_principal(proximal), _principal(distal)])
    towards = np.asarray(proximal.vertices).mean(axis=0) - np.asarray(distal.vertices).mean(axis=0)
    return a if a @ towards > 0 else -a


def main_faces(proximal: trimesh.Trimesh, distal: trimesh.Trimesh
               ) -> tuple[FractureSurface, FractureSurface]:
    """Fracture surfaces of the two main fragments of a wedge fracture, each about its
    :func:`shaft_axis` (the notch a wedge leaves makes the principal axis unreliable)."""
    a_p = shaft_axis(proximal, [_principal(proximal), _principal(distal)])
    a_d = shaft_axis(distal, [_principal(distal), a_p])
    cp, cd = proximal.vertices.mean(axis=0), distal.vertices.mean(axis=0)
    return (fracture_surface(proximal, cd, axis=a_p), fracture_surface(distal, cp, axis=a_d))


def assemble(wedge_mesh: trimesh.Trimesh, label: int, dist: FractureSurface,
             prox: FractureSurface, *, coarse: bool = True) -> tuple[WedgeFit, FragmentFit]:
    """The wedge and the distal fragment reduced onto the proximal one (see module doc).
    The distal fit's chosen candidate carries the joint refinement's transform."""
    wedge = fit_wedge(wedge_mesh, label, prox, coarse=coarse)
    target = merge_faces(prox, wedge.to_distal, wedge.transform)
    fit = register_fragments(dist, target, coarse=coarse)
    wedge, Td, ref_d = joint_refine(wedge, fit.best.transform, dist, prox)
    target = merge_faces(prox, wedge.to_distal, wedge.transform)
    # every candidate rescored against the same (post-joint) target, and the ambiguity
    # checked again there: a rival must not keep a score against another target
    cands = tuple(replace(c, transform=Td, refinement=ref_d, score=pose_score(Td, dist, target))
                  if c is fit.best else replace(c, score=pose_score(c.transform, dist, target))
                  for c in fit.candidates)
    best = next(c for c in cands if c.start == fit.best.start)
    return wedge, FragmentFit(best, cands, rivals_of(best, cands, dist.points), fit.failed)
