"""Virtual reduction of a long-bone shaft fracture from the patient's CT alone.

The chain (Zhang et al.'s, measured here on ground truth): fragments are identified in the
CT (:mod:`kneenav.ct.fragments`), each main fragment gets its marching-cubes surface, and
its *fracture surface* is cut out: the points at its broken end whose normals lie within
:data:`FRACTURE_NORMAL_DEG` of the shaft axis (the cortex outside and the canal wall inside,
perpendicular to the axis, are dropped). The distal fragment's fracture surface is registered
to the proximal one: NDT first (coarse, no correspondences, from several starts about the
shaft) and point-to-plane ICP to finish, with exact closest points on the proximal surface,
then a symmetric point-to-plane refinement on all fracture points of both fragments
(:mod:`kneenav.fracture.fracture_fit`). The plan carries a verdict (accepted, or rejected
with reasons: fit RMS, overlap of the fracture surfaces, interpenetration, ambiguity; see
:mod:`kneenav.fracture.reduction_verdict`). The result is the 4 x 4 that carries the
distal fragment from its scanned pose to its reduced pose (CT patient coordinates, LPS,
mm), the robot's six parameters, the interpenetration and gap of the reduced fragments
(python-fcl and signed distances) and per-stage times.

A wedge (butterfly) fracture, a third main fragment, is assembled by
:mod:`kneenav.fracture.assembly`: the wedge onto the proximal fragment, the distal fragment
onto both, a joint refinement of the two; the wedge's own 4 x 4 and robot parameters come
with the plan and the verdict judges both fits and every pair of reduced pieces. More than
three main fragments are refused.

Which fragment is proximal: of the two largest, the one whose centre lies further superior
(+z in LPS); a wedge is the third largest.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..ct.fragments import Fragments, fragment_surface, identify_fragments
from ..ct.surface import crop_to_bone
from ..errors import KneenavError
from ..io import json_ready
from ..method.verdict import Verdict
from ..registration.result import RegistrationResult
from ..surface import Surface
from ..transforms import apply, invert
from ..volume import Volume
from .assembly import WedgeFit, assemble, hipward_axis, main_faces
from .collision import contact
from .fracture_fit import (
    FRACTURE_DEPTH_MM,
    FRACTURE_NORMAL_DEG,
    FractureSurface,
    FragmentFit,
    fracture_surface,
    register_fragments,
)
from .reduction_verdict import DEFAULT_REDUCTION_POLICY, ReductionPolicy, judge_reduction
from .robot import RobotFrame, RobotParameters, anatomical_frame, patient_frame, robot_parameters

__all__ = ["REDUCTION_THRESHOLD_HU", "FRACTURE_NORMAL_DEG", "FRACTURE_DEPTH_MM",
           "MAX_INTERPENETRATION_MM", "FractureSurface", "Reduction", "fracture_surface",
           "register_fragments", "reduce_fracture", "contact", "reduction_errors"]

#: iso-level for fragment surfaces: half way between soft tissue (~40 HU) and cortex
#: (~1,500 HU), where a blurred edge lies at its true position (300 HU would sit ~0.5 mm
#: outside every face and make the two faces overlap by twice that when reduced)
REDUCTION_THRESHOLD_HU = 700.0
#: reduced fragments overlapping more than this (mm) are flagged
MAX_INTERPENETRATION_MM = DEFAULT_REDUCTION_POLICY.max_interpenetration_mm


@dataclass(frozen=True, eq=False)
class Reduction:
    """A planned reduction of the distal fragment (and of a wedge) onto the proximal one,
    and its verdict."""

    transform: np.ndarray  #: distal fragment: scanned pose -> reduced pose (LPS mm)
    robot: RobotParameters
    fit: FragmentFit
    verdict: Verdict
    distal_points: np.ndarray  #: distal fracture-surface points, scanned pose
    interpenetration_mm: float  #: median depth of the overlapping vertices (see contact),
    #: the largest over the pairs of reduced pieces
    deepest_mm: float  #: deepest vertex of either fragment inside the other
    gap_mm: float
    times_s: dict
    fragments: Fragments | None = None
    meshes: dict = field(default_factory=dict, repr=False)  #: label -> scanned mesh
    proximal: int = 1
    distal: int = 2
    policy: ReductionPolicy = DEFAULT_REDUCTION_POLICY
    touching: float = 0.0  #: distal fracture surface within 1 mm of the proximal, as scanned
    wedge: WedgeFit | None = None  #: a wedge fracture's third fragment, reduced too
    wedge_robot: RobotParameters | None = None  #: the wedge's, about its fracture centre
    #: per pair of reduced pieces ("proximal-distal", ...): its collision.Contact (mm)
    contacts: dict = field(default_factory=dict)
    threshold_hu: float = REDUCTION_THRESHOLD_HU  #: fragment surface iso-level used
    robot_frame: RobotFrame | None = None  #: the distal's robot frame (pivot, axes)
    wedge_robot_frame: RobotFrame | None = None

    @property
    def accepted(self) -> bool:
        return self.verdict.accepted

    @property
    def coarse(self) -> RegistrationResult | None:
        """The chosen start's NDT result (None with ``coarse=False``)."""
        return self.fit.best.coarse

    @property
    def fine(self) -> RegistrationResult | None:
        """The chosen start's point-to-plane ICP result (before the symmetric refinement)."""
        return self.fit.best.fine

    @property
    def flagged(self) -> bool:
        """The reduced fragments interpenetrate by more than MAX_INTERPENETRATION_MM."""
        return self.interpenetration_mm > self.policy.max_interpenetration_mm

    def to_dict(self) -> dict:
        """JSON-ready: every non-finite number (e.g. an undefined planarity) is None."""
        return json_ready(self._dict())

    def _dict(self) -> dict:
        ref = self.fit.best.refinement
        return {
            "transform": self.transform.tolist(),
            "convention": "carries the distal fragment from its scanned pose to its reduced "
                          "pose; CT patient coordinates (LPS, mm)",
            "verdict": self.verdict.to_dict(),
            "policy": self.policy.to_dict(),
            "threshold_hu": self.threshold_hu,
            "robot": {**self.robot.to_dict(), **(
                {} if self.robot_frame is None else self.robot_frame.to_dict())},
            "proximal_fragment": self.proximal,
            "distal_fragment": self.distal,
            "interpenetration_mm": self.interpenetration_mm,
            "deepest_vertex_mm": self.deepest_mm,
            "gap_mm": self.gap_mm,
            "interpenetration_flag": self.flagged,
            "fit": {
                "symmetric_rms_mm": ref.rms_mm,
                "distal_overlap": ref.distal_fraction,
                "proximal_overlap": ref.proximal_fraction,
                "refinement_iterations": ref.iterations,
                "refinement_converged": ref.converged,
                "touching_in_scan": self.touching,
                **self.fit.to_dict(),
            },
            "fine_rms_mm": None if self.fine is None else self.fine.rms,
            "coarse": None if self.coarse is None else self.coarse.model,
            "times_s": dict(self.times_s),
            "fragments_mm3": None if self.fragments is None else list(
                self.fragments.volumes_mm3),
            "contacts": {k: dict(interpenetration_mm=c.median_depth_mm,
                                 deepest_vertex_mm=c.depth_mm, gap_mm=c.gap_mm)
                         for k, c in self.contacts.items()},
            "wedge": None if self.wedge is None else {
                **self.wedge.to_dict(), "robot": {**self.wedge_robot.to_dict(), **(
                    {} if self.wedge_robot_frame is None else self.wedge_robot_frame.to_dict())}},
        }


def reduce_fracture(
    ct: Volume,
    *,
    threshold_hu: float = REDUCTION_THRESHOLD_HU,
    coarse: bool = True,
    frame: str = "patient",
    fragments: Fragments | None = None,
    policy: ReductionPolicy = DEFAULT_REDUCTION_POLICY,
    progress=None,
) -> Reduction:
    """Plan the reduction of the two main fragments of a shaft fracture in ``ct``.

    ``coarse=False`` skips NDT (point-to-plane ICP alone, from the same starts);
    ``frame`` is ``"patient"`` or ``"anatomical"`` (see :mod:`kneenav.fracture.robot`).
    ``progress(stage)`` is called as each stage starts. The result carries a
    :class:`~kneenav.method.verdict.Verdict` (see :mod:`kneenav.fracture.reduction_verdict`):
    a rejected plan is returned, never raised, so that it can be inspected.
    """
    if frame not in ("patient", "anatomical"):
        raise KneenavError(f"frame must be 'patient' or 'anatomical', got {frame!r}")
    if not np.isfinite(threshold_hu):
        raise KneenavError(f"threshold_hu must be a finite HU value, got {threshold_hu}")
    times: dict[str, float] = {}

    def stage(name):
        if progress is not None:
            progress(name)
        times[name] = time.perf_counter()

    def done(name):
        times[name] = time.perf_counter() - times[name]

    stage("fragments")
    if fragments is None:
        ct = crop_to_bone(ct, threshold_hu)
        fr = identify_fragments(ct, threshold_hu)
    else:
        fr = fragments
    done("fragments")
    if len(fr.main) < 2:
        raise KneenavError(
            f"found {len(fr.main)} main fragment(s) in the CT; a reduction needs two (is the "
            "bone broken and the threshold right?)"
        )
    if len(fr.main) > 3:
        raise KneenavError(
            f"found {len(fr.main)} main fragments (a comminuted fracture): more pieces than "
            "the planner handles, a limit of the planner, not a mistake in the CT (it plans "
            "two-fragment and wedge, three-fragment, fractures only). Plan it against an atlas "
            "instead (`kneenav ct reduce CT --to-atlas --side left|right [--atlas MESH]`: the "
            "two largest pieces as proximal and distal, the others as comminution), try "
            "another --threshold (at which small pieces may merge with their neighbours), or "
            "in Python give reduce_fracture(fragments=...) the two or three pieces to align"
        )
    stage("surfaces")
    a, b = fr.main[:2]  # the wedge, when there is one, is the smallest main fragment
    meshes = {lab: fragment_surface(ct, fr, lab, threshold_hu) for lab in fr.main}
    prox_lab, dist_lab = (a, b) if meshes[a].vertices[:, 2].mean() > \
        meshes[b].vertices[:, 2].mean() else (b, a)
    wedge_lab = fr.main[2] if len(fr.main) == 3 else None
    if wedge_lab is None:
        cp, cd = meshes[prox_lab].vertices.mean(axis=0), meshes[dist_lab].vertices.mean(axis=0)
        prox = fracture_surface(meshes[prox_lab], cd)
        dist = fracture_surface(meshes[dist_lab], cp)
    else:
        prox, dist = main_faces(meshes[prox_lab], meshes[dist_lab])
    done("surfaces")
    stage("registration")
    wedge = None
    if wedge_lab is None:
        fit = register_fragments(dist, prox, coarse=coarse)
    else:
        wedge, fit = assemble(meshes[wedge_lab], wedge_lab, dist, prox, coarse=coarse)
    T = fit.best.transform
    done("registration")
    stage("contact")
    placed = {"proximal": meshes[prox_lab], "distal": meshes[dist_lab].copy()}
    placed["distal"].apply_transform(T)
    if wedge is not None:
        placed["wedge"] = meshes[wedge_lab].copy()
        placed["wedge"].apply_transform(wedge.transform)
    near = prox.points.mean(axis=0)
    names = list(placed)
    contacts = {f"{p}-{q}": contact(placed[p], placed[q], near=near)
                for i, p in enumerate(names) for q in names[i + 1:]}
    depth = max(c.median_depth_mm for c in contacts.values())
    deepest = max(c.depth_mm for c in contacts.values())
    gap = contacts["proximal-distal"].gap_mm
    done("contact")
    # the frame's z: the proximal cortex's shaft axis (a cropped fragment's principal axis,
    # which cuts its fracture surface in the two-fragment path, was 15 deg off it)
    up = -prox.axis if wedge is not None else hipward_axis(meshes[prox_lab], meshes[dist_lab])

    def frame_at(pivot):
        return patient_frame(pivot) if frame == "patient" else anatomical_frame(pivot, up)

    robot_frame = frame_at(dist.points.mean(axis=0))
    robot = robot_parameters(T, robot_frame)
    wedge_frame = None if wedge is None else frame_at(wedge.points.mean(axis=0))
    wedge_robot = None if wedge is None else robot_parameters(wedge.transform, wedge_frame)
    touching = float(np.mean(Surface.from_mesh(meshes[prox_lab], check_units=False).closest(
        dist.points).distances < 1.0))
    verdict = judge_reduction(fit, depth, touching=touching, policy=policy, wedge=wedge,
                              contacts={k: c.median_depth_mm for k, c in contacts.items()})
    if threshold_hu != REDUCTION_THRESHOLD_HU:
        verdict = replace(verdict, warnings=verdict.warnings + (
            f"fragment surfaces at {threshold_hu:g} HU: the study measured accuracy at "
            f"{REDUCTION_THRESHOLD_HU:g} HU only; other iso-levels shift the fracture faces "
            "(1200 HU plans were accepted 2 mm / 2.6 deg off, 300 HU 1.1 mm off)",))
    return Reduction(T, robot, fit, verdict, dist.points, depth, deepest, gap, times, fr,
                     meshes, prox_lab, dist_lab, policy, touching, wedge, wedge_robot,
                     contacts, threshold_hu, robot_frame, wedge_frame)


def reduction_errors(T_est, T_true, points) -> tuple[float, float]:
    """(mean point error mm, rotation error deg) of an estimated reduction on ``points``."""
    from ..transforms import rotation_angle_deg

    d = np.linalg.norm(apply(T_est, points) - apply(T_true, points), axis=1)
    return float(d.mean()), rotation_angle_deg(T_est @ invert(T_true))
