"""Reduction of a comminuted fracture in a CT to an atlas (issue #11, item 5's option).

When the fracture surfaces do not fit each other (comminution: bone missing between the
fragments), the distal fragment's reduced pose comes from an intact femur instead: the
CT's fragments (:func:`kneenav.ct.fragments.identify_fragments`) become a label volume,
the two largest are the proximal (the higher along the CT's z, superior) and distal
fragments and every other main one comminution (pieces below the fragment size limit
are left out, as in the default reduction), and the label-volume malalignment
(:func:`kneenav.fracture.labels.label_malalignment`) registers an atlas to the proximal
fragment and the distal fragment to the atlas. Its reduction, brought back into the CT's
patient coordinates, carries the distal fragment from its scanned pose to its reduced pose
(LPS, mm), the convention of :func:`kneenav.fracture.reduction.reduce_fracture`; the robot
parameters are about the distal fragment's gap-bordering full section's centre.

With another person's atlas the reduced pose inherits the atlas's anatomy: errors of
several mm / deg are expected (README, "Femoral shaft fractures").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..ct import crop_to_bone
from ..ct.fragments import Fragments, identify_fragments
from ..errors import KneenavError
from ..method.verdict import Verdict
from ..transforms import apply, invert
from ..volume import Volume
from .collision import Contact, contact
from .labels import LabelMalalignment, label_malalignment
from .malalignment_result import verdict_with_contact
from .reduction import REDUCTION_THRESHOLD_HU
from .robot import RobotFrame, RobotParameters, anatomical_frame, patient_frame, robot_parameters

__all__ = ["AtlasReduction", "reduce_to_atlas", "MAX_ATLAS_RMS_MM", "MAX_OVERLAP_MM",
           "MAX_GAP_MM"]

#: an atlas fit worse than this (mm; another person's femur fits at 1-2 mm) is rejected
MAX_ATLAS_RMS_MM = 2.5
#: a broken CT fragment's fracture surface is rough (a 1-3 mm relief): its near-planar
#: patch takes faces this far from its plane (mm)
ROUGH_PLANE_TOLERANCE_MM = 3.0
#: with no comminution the reduced fragments must meet: a larger gap (mm) is rejected
MAX_GAP_MM = 2.0
#: reduced fragments interpenetrating deeper than this (mm) are rejected
MAX_OVERLAP_MM = 0.5
ATLAS_WARNING = ("reduced to an atlas: the pose inherits the atlas's anatomy (another "
                 "person's femur: errors of several mm / deg expected)")


@dataclass(frozen=True, eq=False)
class AtlasReduction:
    """A reduction planned against an atlas, with the malalignment it came from."""

    transform: np.ndarray  #: distal fragment, scanned -> reduced pose, CT LPS mm
    robot: RobotParameters
    robot_frame: RobotFrame
    verdict: Verdict
    measurement: LabelMalalignment
    fragments: Fragments
    proximal: int  #: fragment labels in ``fragments``
    distal: int
    comminution: tuple
    threshold_hu: float
    #: where the distal fragment's axial position came from: "leg length" (the
    #: comminution's volume) or "registration" (no comminution: its fit to the atlas)
    axial_from: str = "leg length"
    #: python-fcl contact of the proximal and the reduced distal fragment
    after: Contact | None = None

    @property
    def accepted(self) -> bool:
        return self.verdict.accepted

    def summary(self) -> str:
        """One line: ACCEPT / REJECT, the atlas fits, the reasons and the warning."""
        v = self.verdict
        s = f"{'ACCEPT' if v.accepted else 'REJECT'}: atlas fit RMS {v.rms_mm:.2f} mm"
        if v.reasons:
            s += "; " + "; ".join(v.reasons)
        return s + "; warning: " + "; ".join(v.warnings)

    def distal_points(self, radius_mm: float = 20.0) -> np.ndarray:
        """The distal fragment's surface vertices within ``radius_mm`` of the pivot (its
        broken end, scanned pose; LPS mm), where the reduction's error is measured."""
        v = self.measurement.pieces.distal.vertices
        return v[np.linalg.norm(v - self.robot_frame.pivot, axis=1) < radius_mm]

    def to_dict(self) -> dict:
        m = self.measurement.as_dict()
        v = self.verdict.to_dict()
        v["inlier_fraction"] = None  # not measured by the atlas fits
        return {
            "transform": self.transform.tolist(),
            "convention": "carries the distal fragment from its scanned pose to its reduced "
                          "pose; CT patient coordinates (LPS, mm)",
            "method": "atlas",
            "atlas": m["atlas"],
            "verdict": v,
            "threshold_hu": self.threshold_hu,
            "robot": {**self.robot.to_dict(), **self.robot_frame.to_dict()},
            "proximal_fragment": self.proximal,
            "distal_fragment": self.distal,
            "comminution_fragments": list(self.comminution),
            "axial_from": self.axial_from,
            "interpenetration_mm": None if self.after is None else self.after.depth_mm,
            "gap_mm": None if self.after is None else self.after.gap_mm,
            "fragments_mm3": list(self.fragments.volumes_mm3),
            "malalignment": m,
        }


def _verdict(m: LabelMalalignment, after: Contact, comminuted: bool) -> Verdict:
    r = m.result
    reasons = []
    if not comminuted and not after.overlap and after.gap_mm > MAX_GAP_MM:
        reasons.append(f"no comminution between the fragments, yet the reduced fragments are "
                       f"{after.gap_mm:.1f} mm apart (> {MAX_GAP_MM:g} mm): the atlas's "
                       "length does not fit this femur")
    if comminuted:
        reasons.extend(r.reasons)  # the malalignment's own verdict, in the planned pose
    else:
        # the plan moves the distal fragment along the shaft from the measurement's
        # leg-length pose (meaningless without comminution): the measurement's own verdict
        # but with its contact check left to the planned pose's, below (stricter)
        reasons.extend(verdict_with_contact(r, Contact(False, 0.0, after.gap_mm))[1])
    rms = max(r.proximal_rms_mm, r.distal_rms_mm)
    if rms > MAX_ATLAS_RMS_MM:
        reasons.append(f"atlas fit RMS {rms:.2f} mm > {MAX_ATLAS_RMS_MM:g} mm")
    a = after
    if a.overlap and a.depth_mm > MAX_OVERLAP_MM:
        reasons.append(f"reduced fragments interpenetrate by {a.depth_mm:.2f} mm > "
                       f"{MAX_OVERLAP_MM:g} mm")
    return Verdict(accepted=not reasons, reasons=tuple(reasons), warnings=(ATLAS_WARNING,),
                   rms_mm=float(rms), inlier_fraction=float("nan"), n_points=0,
                   converged=bool(r.fits_converged), scales=tuple(r.scales))


def reduce_to_atlas(ct: Volume, side: str, atlas=None, *,
                    threshold_hu: float = REDUCTION_THRESHOLD_HU, frame: str = "patient",
                    fragments: Fragments | None = None) -> AtlasReduction:
    """Plan the distal fragment's reduction in ``ct`` against an intact femur ``atlas``
    (default: the embedded LHDL femur; a left ``side`` is mirrored onto a right atlas)."""
    if frame not in ("patient", "anatomical"):
        raise KneenavError(f"frame must be 'patient' or 'anatomical', got {frame!r}")
    if fragments is None:
        ct = crop_to_bone(ct, threshold_hu)
        fragments = identify_fragments(ct, threshold_hu)
    lab = fragments.labels
    if len(fragments.main) < 2:
        raise KneenavError(f"found {len(fragments.main)} main fragment(s) in the CT; a "
                           "reduction needs two (is the bone broken and the threshold right?)")
    a, b = fragments.main[:2]
    T = lab.ijk_to_lps
    z = {k: float((np.argwhere(lab.array == k)[:, ::-1].mean(axis=0) @ T[2, :3]) + T[2, 3])
         for k in (a, b)}
    prox, dist = (a, b) if z[a] > z[b] else (b, a)  # LPS z is superior: the hip's side
    # the other main fragments are the comminution; small ones (specks) are left out
    comm = tuple(fragments.main[2:])
    m = label_malalignment(lab, side, atlas, proximal=prox, distal=dist, comminution=comm,
                           plane_tolerance_mm=ROUGH_PLANE_TOLERANCE_MM)
    r = m.result
    to_f = r.input_to_frame
    # the axial position: from the leg length the comminution implies; with no
    # comminution (the faces interlock) from the distal fit to the atlas itself (measured:
    # the leg-length placement of two rough faces put an oracle 19 mm off along the shaft)
    shift = 0.0 if comm else -r.axial_correction_mm
    S = np.eye(4)
    S[2, 3] = shift
    reduction = S @ r.distal_reduction  # case frame; the shift is along its z
    T_red = invert(to_f) @ reduction @ to_f
    # the pivot: the centre of the distal fragment's full section beside the gap
    # (case frame, reduced pose) brought back to its scanned pose in the CT
    pivot = apply(invert(reduction @ to_f),
                  np.array([[0.0, 0.0, r.section_levels_mm[1] + shift]]))[0]
    up = invert(to_f)[:3, :3] @ np.array([0.0, 0.0, 1.0])
    rf = patient_frame(pivot) if frame == "patient" else anatomical_frame(pivot, up)
    reduced = m.pieces.distal.copy()
    reduced.apply_transform(T_red)
    after = contact(m.pieces.proximal, reduced)  # the fragments in the planned pose
    return AtlasReduction(T_red, robot_parameters(T_red, rf), rf, _verdict(m, after, bool(comm)),
                          m, fragments, prox, dist, comm, float(threshold_hu),
                          "leg length" if comm else "registration", after)
