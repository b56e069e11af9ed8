"""Target registration error of the navigation estimate, in the atlas frame.

The atlas's landmarks are the navigation *estimate*; the patient's true landmarks carried
into atlas coordinates by the registration transform are the *truth*; every error is
``estimate - truth`` expressed in the atlas frame (``atlas_landmarks.frame()``: x toward
the patient's right, y anterior, z proximal along the mechanical axis). Planes are the
atlas's: transverse (normal z), frontal (normal y) and sagittal (normal x). Each angle is
the signed angle between the two axes after projecting both into the plane.

Sign conventions (identical clinical meaning for left and right femurs, via ``side_sign``
= +1 right, -1 left, of the atlas). Each angular error is the rotation that carries the
true axis onto the estimated one, read as a rotation of the *distal femur* (an implant
aligned to the estimate) relative to the true axis:

* frontal plane, **more varus positive**: the distal end of the estimated axis lies more
  *medial* than the true one (its proximal end more lateral). For a proximal-pointing axis
  (mechanical: knee -> hip; anatomic: along the shaft, proximally) that is a rotation
  from truth to estimate about the atlas's +y (anterior) axis by ``+angle * side_sign``.
  A patient whose distal femur is rotated into varus (its distal end swung medially about
  the knee centre, relative to its own hip and shaft) gives a positive error after the
  distal points are registered, because the atlas then predicts a normal femur.
* sagittal plane, **more extended positive**: the distal end of the estimated axis lies
  more *anterior* (proximal end more posterior): rotation from truth to estimate about
  the atlas's +x axis by +angle (the same for both sides, since flexion-extension is about
  the ML axis and x, y, z keep their meaning). For the AP axis (Whiteside's line, pointing
  anterior) the same rotation lifts its anterior end proximally.
* transverse plane, **more externally rotated positive**: the estimated AP axis (anterior
  end) is turned toward *lateral* relative to the true one: rotation from truth to
  estimate about the atlas's -z axis by ``+angle * side_sign``.
* knee centre: ``ml`` positive when the estimate is *lateral* of the truth
  (``side_sign * dx``), ``ap`` positive when it is *anterior* (``dy``), mm.

Which AP axis: in the transverse plane, the AP axis as the library defines it
(``ap_axis``: Whiteside's line projected into the femur's own transverse plane), so a
varus/valgus or flexion error does not leak into rotation through the sagittal tilt of
Whiteside's line; in the sagittal plane, Whiteside's line as digitized (notch -> trochlear
groove, ``ap_axis_raw``), because the projected axis has, by construction, no sagittal
tilt of its own relative to the mechanical axis.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..anatomy.landmarks import FemurLandmarks
from ..errors import KneenavError
from ..transforms import as_transform

__all__ = ["TRE", "TRE_FIELDS", "TRE_LABELS", "tre", "signed_plane_angle_deg"]

#: the measured errors, in the published Table 1 order
TRE_FIELDS = (
    "knee_ml_mm",
    "knee_ap_mm",
    "mech_frontal_deg",
    "mech_sagittal_deg",
    "anat_frontal_deg",
    "anat_sagittal_deg",
    "ap_transverse_deg",
    "ap_sagittal_deg",
)

#: human-readable labels (Table 1 / Figure 2)
TRE_LABELS = {
    "knee_ml_mm": "Knee centre ML (mm, +lateral)",
    "knee_ap_mm": "Knee centre AP (mm, +anterior)",
    "mech_frontal_deg": "Mechanical axis frontal (deg, +varus)",
    "mech_sagittal_deg": "Mechanical axis sagittal (deg, +extension)",
    "anat_frontal_deg": "Anatomic axis frontal (deg, +varus)",
    "anat_sagittal_deg": "Anatomic axis sagittal (deg, +extension)",
    "ap_transverse_deg": "AP axis transverse (deg, +external)",
    "ap_sagittal_deg": "AP axis sagittal (deg, +extension)",
}


@dataclass(frozen=True)
class TRE:
    """Target registration errors (estimate - truth) in the atlas frame; see module doc."""

    knee_ml_mm: float
    knee_ap_mm: float
    mech_frontal_deg: float
    mech_sagittal_deg: float
    anat_frontal_deg: float
    anat_sagittal_deg: float
    ap_transverse_deg: float
    ap_sagittal_deg: float
    #: registration RMS closest-point distance (mm); NaN when not given
    rms_mm: float = float("nan")
    #: knee-centre error along the mechanical axis (mm, + proximal); not in Table 1
    knee_pd_mm: float = float("nan")

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}

    def max_abs(self) -> tuple[float, float]:
        """(largest |mm| error, largest |deg| error) over the Table 1 fields."""
        mm = max(abs(getattr(self, f)) for f in TRE_FIELDS if f.endswith("_mm"))
        deg = max(abs(getattr(self, f)) for f in TRE_FIELDS if f.endswith("_deg"))
        return mm, deg


def signed_plane_angle_deg(a, b, normal) -> float:
    """Signed angle (deg) from ``a`` to ``b`` after projecting both into the plane of ``normal``.

    Positive by the right-hand rule about ``normal``.
    """
    n = np.asarray(normal, float)
    n = n / np.linalg.norm(n)
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    a = a - (a @ n) * n
    b = b - (b @ n) * n
    return float(np.degrees(np.arctan2(n @ np.cross(a, b), a @ b)))


def tre(
    patient_landmarks: FemurLandmarks,
    transform,
    atlas_landmarks: FemurLandmarks,
    rms: float | None = None,
) -> TRE:
    """TRE of a registration ``transform`` (patient -> atlas coordinates, rigid or affine).

    ``patient_landmarks`` are the patient's true landmarks in patient coordinates;
    ``atlas_landmarks`` the atlas's (the navigation estimate). ``rms`` (mm) is stored as
    given. A reflecting transform (mirrored contralateral patient) is fine.
    """
    for what, lm in (("patient_landmarks", patient_landmarks),
                     ("atlas_landmarks", atlas_landmarks)):
        if not isinstance(lm, FemurLandmarks):
            raise KneenavError(f"tre: {what} must be FemurLandmarks, got {type(lm).__name__}")
    T = as_transform(transform)
    truth = patient_landmarks.transformed(T)
    est = atlas_landmarks
    F = est.frame()
    x, y, z = F[:3, 0], F[:3, 1], F[:3, 2]
    s = est.side_sign
    d = est.knee_center - truth.knee_center

    def frontal(e, t):
        return s * signed_plane_angle_deg(t, e, y)

    def sagittal(e, t):
        return signed_plane_angle_deg(t, e, x)

    return TRE(
        knee_ml_mm=float(s * (d @ x)),
        knee_ap_mm=float(d @ y),
        mech_frontal_deg=frontal(est.mechanical_axis, truth.mechanical_axis),
        mech_sagittal_deg=sagittal(est.mechanical_axis, truth.mechanical_axis),
        anat_frontal_deg=frontal(est.anatomic_axis_direction, truth.anatomic_axis_direction),
        anat_sagittal_deg=sagittal(est.anatomic_axis_direction, truth.anatomic_axis_direction),
        ap_transverse_deg=s * signed_plane_angle_deg(truth.ap_axis, est.ap_axis, -z),
        ap_sagittal_deg=sagittal(est.ap_axis_raw, truth.ap_axis_raw),
        rms_mm=float("nan") if rms is None else float(rms),
        knee_pd_mm=float(d @ z),
    )
