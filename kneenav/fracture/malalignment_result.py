"""The result of a malalignment measurement, its verdict, and scoring against a truth.

Never a good-looking number that cannot be trusted: :func:`verdict` names the DOFs a
measurement cannot vouch for (their ``within_tolerance`` is None, the CLI prints no value
for them and exits 1), with the reasons.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import KneenavError
from .collision import Contact
from .decompose import DOF, TOLERANCES, Malalignment, shortest_turn_deg
from .handedness import SideCheck

__all__ = ["MalalignmentResult", "score", "verdict", "verdict_with_contact", "KEYS"]

#: every measured value: the six DOFs and leg length
KEYS = (*DOF, "leg_length_mm")
#: what an undetermined periaxial angle of the proximal fit takes with it: the frame's x
#: and y axes, so the translations and the rotations about them, and the rotation itself
#: (measured on 27 simulated cases with another person's atlas: flagged fits moved x and y by
#: up to 64 mm, flexion/extension and varus/valgus by up to 24 deg)
ROTATION_DEPENDENT = ("x_mm", "y_mm", "flexion_extension_deg", "varus_valgus_deg",
                      "rotation_deg")


#: the reduced fragments may touch: rough fracture faces reduced exactly cross by up to
#: about 1 mm at their deepest vertex (measured on CT-derived faces)
MAX_OVERLAP_MM = 2.0


#: a periaxial malrotation beyond this (deg) is no shaft fracture's (the paper's largest of
#: 27 cases: 83 deg) but a fit turned about the shaft (measured: errors of 141-224 deg on
#: flagged simulated cases and on one unflagged label case)
MAX_ROTATION_DEG = 90.0
#: a fit of either fragment to the atlas with a larger RMS (mm) does not fit this femur:
#: the largest of 135 study runs that were right was 2.45 mm; a right femur measured as
#: a left one fitted at 3.52 mm and was accepted with 49 mm and 87 deg of error
MAX_FIT_RMS_MM = 3.0


#: a proximal fragment without the femoral head in view (a piece of shaft, or one whose top
#: the field of view cuts through the neck or trochanters) has its periaxial angle fixed
#: only by its cross-sections (the linea aspera, the bow, what is left of the trochanters);
#: an atlas that fits it worse than this (mm RMS, after the isotropic scale) has other
#: cross-sections, which turn the fit (measured on the study's LHDL and MC22_r arms, seeds
#: 0-2, 99 such runs: all 42 fits below 0.70 mm within 14.4 deg of the true rotation; of 57
#: at 0.81 mm or more, 30 off by 15-176 deg) and misplace its leg length, read from the
#: atlas's bone below the fracture (those 57: up to 11.1 mm off, 8 by more than 5 mm; every
#: other run within 2.0 mm); seed 3 agrees (14 / 17 runs, 10 off by 18-177 deg, leg length
#: up to 11.9 mm off), and so does the hold-out seed 4 (14 / 16, 6 off by 18-158 deg, leg
#: length up to 7.7 mm off)
MAX_SHAFT_RMS_MM = 0.75


def verdict(rotation_ambiguous: bool, fits_converged: bool, after: Contact,
            rotation_deg: float = 0.0, fit_rms_mm: tuple = (),
            refit_failure: str | None = None, shaft_rms_mm: float | None = None,
            side_check: SideCheck | None = None) -> tuple:
    """``(unreliable DOFs, reasons)`` of a measurement from its own signals (no truth);
    ``fit_rms_mm``: the (proximal, distal) fits' RMS; ``refit_failure``: why the
    whole-surface refit (:mod:`kneenav.fracture.refine`) failed, if it did;
    ``shaft_rms_mm``: the proximal fit's RMS when that fragment shows no femoral head
    (see ``MAX_SHAFT_RMS_MM``), None when the head is seen; ``side_check``: the femoral
    head or condyles fitted as given and mirrored (:mod:`kneenav.fracture.handedness`),
    None when neither is in view."""
    bad, why = set(), []
    if side_check is not None and side_check.other_side:  # every DOF's sign and frame
        bad |= set(KEYS)
        why.append(side_check.reason())
    if shaft_rms_mm is not None and not shaft_rms_mm <= MAX_SHAFT_RMS_MM:  # NaN too
        bad |= set(KEYS)
        why.append(f"the proximal fragment shows no femoral head (a piece of shaft, or its "
                   f"top cut by the field of view) and fits the atlas at {shaft_rms_mm:.2f} "
                   f"mm RMS (> {MAX_SHAFT_RMS_MM:g} mm): its cross-sections are not the "
                   "atlas's, so neither its periaxial angle nor the atlas bone its leg "
                   "length is read from is determined (measured: 40 of 74 such fits off by "
                   "15-177 deg, leg length up to 11.9 mm off, in four study seeds); no DOF "
                   "is measured; a scan showing the femoral head, the contralateral femur "
                   "as the atlas, or several atlases (--atlas A --atlas B) may settle it")
    worst = float(np.max(fit_rms_mm)) if len(fit_rms_mm) else 0.0  # NaN propagates
    if not np.isfinite(worst) or worst > MAX_FIT_RMS_MM:
        bad |= set(KEYS)
        why.append(f"a fragment fits the atlas at {worst:.2f} mm RMS (> {MAX_FIT_RMS_MM:g} mm): "
                   "it does not look like this femur; check --side, which piece is proximal "
                   "and which distal, and the atlas")
    if not np.isfinite(rotation_deg):
        bad |= set(ROTATION_DEPENDENT)
        why.append("the periaxial rotation is not a number: the distal fit failed")
    if abs(rotation_deg) > MAX_ROTATION_DEG:
        bad |= set(ROTATION_DEPENDENT)
        why.append(f"a periaxial rotation of {rotation_deg:.0f} deg is implausible (beyond "
                   f"+-{MAX_ROTATION_DEG:.0f} deg): a fragment's fit is turned about the shaft")
    if refit_failure:
        bad |= set(KEYS)
        why.append(f"the refit on the whole bone surface failed ({refit_failure}): what is "
                   "left are the sampled fits it starts from, which stop early")
    elif not fits_converged:
        bad |= set(KEYS)
        why.append("a registration stopped at its iteration cap, still creeping along the "
                   "shaft: every DOF depends on where it stopped (measured before the "
                   "whole-surface refit: up to 4 mm / 5 deg)")
    if after.overlap and after.depth_mm > MAX_OVERLAP_MM:
        bad |= set(KEYS)
        why.append(f"the reduced fragments interpenetrate by {after.depth_mm:.1f} mm: the "
                   "two fits disagree")
    if rotation_ambiguous:
        bad |= set(ROTATION_DEPENDENT)
        why.append("the periaxial rotation is ambiguous (proximal fits turned apart about the "
                   "shaft fit about equally well, or the fitted shaft's bow is turned from "
                   "the atlas's): rotation, x, y, flexion/extension and varus/valgus are not "
                   "measured; a scan showing the femoral head or the condyles, or several "
                   "atlases (--atlas A --atlas B), may settle it")
    return tuple(k for k in KEYS if k in bad), tuple(why)


@dataclass(frozen=True, eq=False)
class MalalignmentResult:
    """The measured malalignment of the distal fragment and how it was obtained.

    Transforms: ``input_to_frame`` maps the input (scan) coordinates rigidly into the case
    frame (patient mm; x toward the atlas side's right, y anterior, z proximal, origin at
    the proximal fragment's most distal full section; for a mirrored case it includes the
    mirror); ``distal_reduction`` maps the distal fragment, in the case frame, to its
    neutral position; ``displacement`` is its inverse (the malalignment as a motion).
    """

    malalignment: Malalignment
    leg_length_mm: float
    leg_length_sections_mm: float
    z_registration_mm: float
    side: str
    tolerances: dict
    within_tolerance: dict
    proximal_rms_mm: float
    distal_rms_mm: float
    scales: tuple
    input_to_frame: np.ndarray
    distal_reduction: np.ndarray
    displacement: np.ndarray
    proximal_to_atlas: np.ndarray
    atlas: str
    mirrored: bool
    section_areas_mm2: tuple
    comminution_volume_mm3: float
    after_reduction: Contact
    #: True when proximal fits turned apart about the shaft fit the proximal fragment about
    #: equally well, or when the chosen fit of a piece of shaft without the femoral head has
    #: its anterior bow turned by more than ``bow.BOW_TOLERANCE_DEG`` from the atlas's, or
    #: when a distal piece of shaft without the condyles has such fits turned apart:
    #: rotation (and x, y with it) is then unreliable
    rotation_ambiguous: bool
    #: False when the proximal 9-DOF or the distal fit stopped at its iteration cap, still
    #: creeping along a flat valley (a shaft): the result then depends on the sample set
    #: and the start (measured: up to 4 mm / 5 deg), so treat it as unreliable
    fits_converged: bool
    time_s: float
    timings: dict = field(default_factory=dict)
    #: case-frame z (mm) of the proximal fragment's and the reduced distal fragment's
    #: gap-bordering full sections (where ``section_areas_mm2`` are measured)
    section_levels_mm: tuple = ()
    #: the shift (mm, case-frame z) that moved the distal fragment from where its atlas fit
    #: put it to where the leg length puts it
    axial_correction_mm: float = 0.0
    #: the DOFs (``DOF`` keys and ``leg_length_mm``) this measurement cannot vouch for, and
    #: why (:func:`verdict`); their ``within_tolerance`` is None
    unreliable: tuple = ()
    reasons: tuple = ()
    #: False when the proximal fragment does not show the femoral head (a piece of shaft, or
    #: its top cut by the field of view): its periaxial angle then rests on its
    #: cross-sections alone (see ``MAX_SHAFT_RMS_MM``)
    femoral_head_in_view: bool = True
    #: the femoral head (or, without it, the condyles) fitted as given and mirrored: the
    #: side given checked (:mod:`kneenav.fracture.handedness`); None when neither is in view
    side_check: SideCheck | None = None

    @property
    def accepted(self) -> bool:
        """True when every DOF can be used; else see ``reasons`` and ``unreliable``."""
        return not self.unreliable

    def as_dict(self) -> dict:
        """The ``malalignment.json`` layout (the simulator's ``truth.json`` keys) and more."""
        return {
            **self.malalignment.as_dict(),
            "leg_length_mm": self.leg_length_mm,
            "leg_length_sections_mm": self.leg_length_sections_mm,
            "z_registration_mm": self.z_registration_mm,
            "side": self.side,
            "within_tolerance": dict(self.within_tolerance),
            "tolerances": dict(self.tolerances),
            "proximal_rms_mm": self.proximal_rms_mm,
            "distal_rms_mm": self.distal_rms_mm,
            "scales": list(self.scales),
            "atlas": self.atlas,
            "mirrored": self.mirrored,
            "section_areas_mm2": list(self.section_areas_mm2),
            "section_levels_mm": list(self.section_levels_mm),
            "axial_correction_mm": self.axial_correction_mm,
            "comminution_volume_mm3": self.comminution_volume_mm3,
            "after_reduction": {"overlap": self.after_reduction.overlap,
                                "depth_mm": self.after_reduction.depth_mm,
                                "gap_mm": self.after_reduction.gap_mm},
            "input_to_frame": self.input_to_frame.tolist(),
            "distal_reduction": self.distal_reduction.tolist(),
            "displacement": self.displacement.tolist(),
            "proximal_to_atlas": self.proximal_to_atlas.tolist(),
            "accepted": self.accepted,
            "unreliable": list(self.unreliable),
            "reasons": list(self.reasons),
            "rotation_ambiguous": self.rotation_ambiguous,
            "femoral_head_in_view": self.femoral_head_in_view,
            "side_check": None if self.side_check is None else self.side_check.to_dict(),
            "fits_converged": self.fits_converged,
            "time_s": self.time_s,
            "timings": dict(self.timings),
        }


def verdict_with_contact(r: MalalignmentResult, after: Contact) -> tuple:
    """:func:`verdict` of a measurement's own signals, with ``after`` as the contact of the
    reduced fragments (a plan's pose instead of the measurement's)."""
    return verdict(r.rotation_ambiguous, r.fits_converged, after, r.malalignment.rotation_deg,
                   (r.proximal_rms_mm, r.distal_rms_mm), r.timings.get("refine_failed"),
                   None if r.femoral_head_in_view else r.proximal_rms_mm, r.side_check)


def score(estimate: dict, truth: dict) -> dict:
    """Per-DOF error (estimate - truth) and whether it lies within the clinical tolerance.
    An angle's error is the shortest turn between the two, within +-180 deg (an estimate of
    -175 deg against 170 deg is 15 deg off, not 345)."""
    missing = [k for k in KEYS if k not in estimate or k not in truth]
    if missing:
        raise KneenavError(f"cannot score: {missing} missing from the estimate or the truth")
    err = {k: float(estimate[k]) - float(truth[k]) for k in KEYS}
    err = {k: shortest_turn_deg(v) if k.endswith("_deg") else v for k, v in err.items()}
    return {"error": err, "within_tolerance": {k: abs(v) <= TOLERANCES[k] for k, v in err.items()}}
