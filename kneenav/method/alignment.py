"""The published initial alignment of a patient femur to the atlas (patient -> atlas, 4 x 4).

Protocol: superimpose the patient's knee centre on the atlas's, align the mechanical axes
and the (projected) AP axes, then scale along the atlas's ML and AP directions by the
ratios of the distal-femur dimensions (``ml_width_mm``, ``ap_depth_mm``). The
proximal-distal direction is not scaled.

Left patient, right atlas (or the reverse): the method's fracture work mirrors the
contralateral femur, and so does this function by default (``mirror=True``): the patient
is first reflected across its own sagittal plane through its knee centre, which turns a
left femur into a right one without moving the knee centre, the mechanical axis or the AP
axis. The returned transform then has a negative determinant, and
``patient_landmarks.transformed(T)`` reports the mirrored side. Pass ``mirror=False`` to
refuse mixed sides with a :class:`~kneenav.errors.KneenavError` instead.
"""

from __future__ import annotations

import numpy as np

from ..anatomy.landmarks import POINT_FIELDS, FemurLandmarks, side_from_points
from ..anatomy.mirror import sagittal_reflection as mirror_transform
from ..errors import KneenavError

__all__ = [
    "initial_alignment",
    "mirror_transform",
    "digitized_landmarks",
    "geometric_side",
    "check_side",
    "DIGITIZED_LANDMARKS",
    "ALIGNMENT_SCALE_RANGE",
]

#: the alignment's AP / ML ratios must lie in this range: outside it the landmarks and the
#: atlas are in different units or the landmarks are wrong (no femur is 40 % off another)
ALIGNMENT_SCALE_RANGE = (0.7, 1.4)


def initial_alignment(
    patient_landmarks: FemurLandmarks,
    atlas_landmarks: FemurLandmarks,
    *,
    scale: bool = True,
    mirror: bool = True,
) -> np.ndarray:
    """Initial 4 x 4 transform carrying patient coordinates (mm) into atlas coordinates.

    ``scale=False`` gives the rigid alignment only. See the module docstring for the
    protocol and the handling of opposite sides (``mirror``).
    """
    for lm, what in ((patient_landmarks, "patient_landmarks"),
                     (atlas_landmarks, "atlas_landmarks")):
        if not isinstance(lm, FemurLandmarks):
            hint = " (an Atlas: pass its .landmarks)" if hasattr(lm, "surface") else ""
            raise KneenavError(f"{what} must be FemurLandmarks, got {type(lm).__name__}{hint}")
    check_side(patient_landmarks, "patient landmarks")
    check_side(atlas_landmarks, "atlas landmarks")
    M = np.eye(4)
    if patient_landmarks.side != atlas_landmarks.side:
        if not mirror:
            raise KneenavError(
                f"the patient femur is {patient_landmarks.side} but the atlas is "
                f"{atlas_landmarks.side}; pass mirror=True to mirror the patient (as the "
                "method does for contralateral femurs) or use an atlas of the same side"
            )
        M = mirror_transform(patient_landmarks)
        patient_landmarks = patient_landmarks.transformed(M)
    Fp = patient_landmarks.frame()
    Fa = atlas_landmarks.frame()
    S = np.eye(4)
    if scale:
        S[0, 0] = atlas_landmarks.ml_width_mm / patient_landmarks.ml_width_mm
        S[1, 1] = atlas_landmarks.ap_depth_mm / patient_landmarks.ap_depth_mm
        lo, hi = ALIGNMENT_SCALE_RANGE
        if not (lo <= S[0, 0] <= hi and lo <= S[1, 1] <= hi):
            raise KneenavError(
                f"the initial alignment would scale ML by {S[0, 0]:.3g} and AP by "
                f"{S[1, 1]:.3g} (allowed {lo}-{hi}): the patient landmarks and the atlas are "
                "in different units (mm?) or the landmarks are wrong; check them"
            )
    return Fa @ S @ np.linalg.inv(Fp) @ M


#: landmarks digitized with the stylus for the initial alignment, with the hip centre (from
#: pivoting): every point field but the anatomic-axis point
DIGITIZED_LANDMARKS = tuple(n for n in POINT_FIELDS if n != "anatomic_axis_point")


def geometric_side(landmarks: FemurLandmarks) -> str:
    """The side the landmark *geometry* says (:meth:`FemurLandmarks.geometric_side`); the
    declared side when the geometry is too ambiguous to tell."""
    return landmarks.geometric_side() or landmarks.side


def check_side(landmarks: FemurLandmarks, what: str = "landmarks",
               declared: str | None = None) -> None:
    """Refuse landmarks whose declared side (``declared``, else their own) contradicts
    their geometry (a left femur labelled right would skip the mirroring and misalign the
    axes by ~15 deg)."""
    side = declared or landmarks.side
    geo = geometric_side(landmarks)
    if geo != side:
        x = landmarks.frame()[:3, 0]
        d = float(np.dot(landmarks.lateral_epicondyle - landmarks.medial_epicondyle, x))
        raise KneenavError(
            f"the {what} say {side} but their geometry is a {geo} femur: the "
            f"lateral epicondyle lies {abs(d):.0f} mm to the patient's {geo} of the medial "
            "one (frame from the hip centre, knee centre and AP axis). Use the side of the "
            f"operated femur ({geo}?), else re-digitize the epicondyles (swapped?) and the "
            "trochlear groove / intercondylar notch"
        )


def _ap_measure(lm: FemurLandmarks) -> float:
    """Trochlear groove to the *most posterior* posterior condyle, along the AP axis (mm):
    the same approximation :mod:`kneenav.anatomy.files` makes for a Markups file without
    ``ap_depth_mm``; like the detector's AP extent it reaches the most posterior bone."""
    y = np.array([lm.trochlear_groove, lm.medial_posterior_condyle,
                  lm.lateral_posterior_condyle]) @ lm.ap_axis
    return float(y[0] - y[1:].min())


def digitized_landmarks(points: dict, side: str, atlas_landmarks: FemurLandmarks
                        ) -> FemurLandmarks:
    """FemurLandmarks from stylus-digitized landmark points (``DIGITIZED_LANDMARKS``, mm).

    Intraoperatively the distal dimensions are measured as the epicondylar width and the
    trochlear-groove-to-posterior-condyles depth; they are rescaled by the atlas's own ratio
    of those measures to its ``ml_width_mm`` / ``ap_depth_mm``, so the patient / atlas
    ratios compare like with like. The anatomic axis is not digitized: the mechanical axis
    stands in. The declared ``side`` is checked against the geometry.
    """
    from dataclasses import replace

    missing = [n for n in DIGITIZED_LANDMARKS if n not in points]
    if missing:
        how = " (pivot the leg: 'pivot start' ... 'pivot stop')" if "hip_center" in missing else ""
        raise KneenavError(
            f"initial alignment needs the landmarks {', '.join(missing)}{how}; digitize them"
        )
    knee = np.asarray(points["knee_center"], float)
    hip = np.asarray(points["hip_center"], float)
    length = float(np.linalg.norm(hip - knee))
    if length < 200.0:
        raise KneenavError(
            f"hip centre is only {length:.0f} mm from the knee centre; a femur is 350-550 mm "
            "long: check the pivoting and the knee-centre landmark"
        )
    # built with the side its geometry shows (FemurLandmarks refuses a contradiction), so
    # that check_side reports one in the digitizing surgeon's terms
    geo = side_from_points(hip, knee, points["medial_epicondyle"], points["lateral_epicondyle"],
                           points["trochlear_groove"], points["intercondylar_notch"])
    draft = FemurLandmarks(
        side=geo or side,
        anatomic_axis_point=knee,
        anatomic_axis_direction=(hip - knee) / length,
        ml_width_mm=1.0,
        ap_depth_mm=1.0,
        info={"source": "digitized", "anatomic_axis": "mechanical axis stand-in"},
        **{n: np.asarray(points[n], float) for n in DIGITIZED_LANDMARKS},
    )
    check_side(draft, "digitized landmarks", declared=side)
    ml = draft.epicondylar_width_mm * atlas_landmarks.ml_width_mm \
        / atlas_landmarks.epicondylar_width_mm
    ap = _ap_measure(draft) * atlas_landmarks.ap_depth_mm / _ap_measure(atlas_landmarks)
    if not (np.isfinite(ml) and np.isfinite(ap) and ml > 0 and ap > 0):
        raise KneenavError(
            "the digitized landmarks give no positive distal width/depth: check the "
            "epicondyles, posterior condyles and trochlear groove"
        )
    return replace(draft, ml_width_mm=float(ml), ap_depth_mm=float(ap))
