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

from ..anatomy.landmarks import FemurLandmarks
from ..anatomy.mirror import sagittal_reflection as mirror_transform
from ..errors import KneenavError

__all__ = ["initial_alignment", "mirror_transform"]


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
    return Fa @ S @ np.linalg.inv(Fp) @ M
