"""Anatomical plausibility of a detected landmark set: a detector checks its own output.

Each check compares one measurement with the range adult femora show (with margin); the
first one outside its range raises a KneenavError naming the bone and the check, so a
wrong detection (knee centre at the femoral neck, epicondyles on the shaft) is refused
instead of returned. The ranges are a frozen :class:`PlausibleFemur`; pass another to
:func:`kneenav.anatomy.detect_landmarks` for unusual bones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import KneenavError
from .landmarks import FemurLandmarks

__all__ = ["PlausibleFemur", "DEFAULT_PLAUSIBILITY", "check_plausible"]


@dataclass(frozen=True)
class PlausibleFemur:
    """Ranges (mm, deg) a detected adult femur must fall in."""

    mechanical_axis_mm: tuple[float, float] = (300.0, 550.0)
    epicondylar_width_mm: tuple[float, float] = (55.0, 110.0)
    ap_vs_epicondylar_deg: tuple[float, float] = (70.0, 110.0)
    mechanical_anatomic_deg: tuple[float, float] = (0.0, 15.0)
    head_radius_mm: tuple[float, float] = (14.0, 35.0)
    ml_width_mm: tuple[float, float] = (50.0, 120.0)
    ap_depth_mm: tuple[float, float] = (40.0, 100.0)
    #: the knee centre lies in this distal fraction of the bone, the hip centre in the
    #: same proximal fraction (fractions of the bone's extent along the mechanical axis)
    end_fraction: float = 0.15
    #: greatest distance (mm) of the knee centre from the epicondyle midpoint
    knee_to_epicondyles_mm: float = 35.0
    #: least distance (mm) by which each posterior condyle lies behind its epicondyle
    condyle_behind_epicondyle_mm: float = 5.0


DEFAULT_PLAUSIBILITY = PlausibleFemur()


def _angle(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b), -1.0, 1.0))))


def _in(name: str, what: str, value: float, rng: tuple[float, float], unit: str) -> None:
    lo, hi = rng
    if not (np.isfinite(value) and lo <= value <= hi):
        raise KneenavError(
            f"{name}: implausible landmarks: {what} is {value:.1f} {unit} (an adult femur: "
            f"{lo:g}-{hi:g} {unit}); the detection failed on this mesh: check that it is one "
            "whole femur in millimetres, or supply landmarks"
        )


def check_plausible(
    lm: FemurLandmarks,
    name: str,
    vertices=None,
    ranges: PlausibleFemur = DEFAULT_PLAUSIBILITY,
) -> None:
    """Raise KneenavError naming ``name`` and the failed check if ``lm`` is not a plausible
    adult femur; ``vertices`` (the bone's mesh, same coordinates) enables the checks that
    the hip centre is at the proximal end and the knee centre at the distal end."""
    r = ranges
    _in(name, "the mechanical axis (hip centre to knee centre)",
        float(np.linalg.norm(lm.hip_center - lm.knee_center)), r.mechanical_axis_mm, "mm")
    _in(name, "the epicondylar width", lm.epicondylar_width_mm, r.epicondylar_width_mm, "mm")
    z = lm.mechanical_axis
    epi = lm.epicondylar_axis - np.dot(lm.epicondylar_axis, z) * z
    epi_norm = float(np.linalg.norm(epi))
    ap_vs_epi = _angle(lm.ap_axis, epi / epi_norm) if epi_norm > 1e-9 else 0.0
    _in(name, "the angle of the AP axis (Whiteside) to the epicondylar axis", ap_vs_epi,
        r.ap_vs_epicondylar_deg, "deg")
    _in(name, "the mechanical-anatomic angle", lm.mechanical_anatomic_angle_deg,
        r.mechanical_anatomic_deg, "deg")
    if "head_radius_mm" in lm.info:
        _in(name, "the femoral head radius", float(lm.info["head_radius_mm"]),
            r.head_radius_mm, "mm")
    _in(name, "the distal ML width", lm.ml_width_mm, r.ml_width_mm, "mm")
    _in(name, "the distal AP depth", lm.ap_depth_mm, r.ap_depth_mm, "mm")
    epi_mid = 0.5 * (lm.medial_epicondyle + lm.lateral_epicondyle)
    d_knee = float(np.linalg.norm(lm.knee_center - epi_mid))
    _in(name, "the distance of the knee centre from the epicondyle midpoint", d_knee,
        (0.0, r.knee_to_epicondyles_mm), "mm")
    F = lm.to_frame(np.array([lm.medial_epicondyle, lm.lateral_epicondyle,
                              lm.medial_posterior_condyle, lm.lateral_posterior_condyle]))
    for side, epi_y, pc_y in (("medial", F[0, 1], F[2, 1]), ("lateral", F[1, 1], F[3, 1])):
        _in(name, f"the depth of the {side} posterior condyle behind the {side} epicondyle",
            float(epi_y - pc_y), (r.condyle_behind_epicondyle_mm, np.inf), "mm")
    geo = lm.geometric_side()
    if geo is not None and geo != lm.side:
        raise KneenavError(
            f"{name}: implausible landmarks: the epicondyles say {geo} femur, the detected "
            f"side is {lm.side}; the detection failed on this mesh"
        )
    if vertices is not None:
        h = lm.to_frame(np.asarray(vertices, dtype=float))[:, 2]
        lo, hi = float(h.min()), float(h.max())
        span = max(hi - lo, 1e-9)
        knee_frac = (0.0 - lo) / span  # the knee centre is the frame origin
        hip_frac = (hi - float(lm.to_frame(lm.hip_center[None])[0, 2])) / span
        _in(name, "the knee centre's height above the distal end (fraction of the bone)",
            knee_frac, (-0.01, r.end_fraction), "")
        _in(name, "the hip centre's depth below the proximal end (fraction of the bone)",
            hip_frac, (-0.01, r.end_fraction), "")
