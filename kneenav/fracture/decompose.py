"""The malalignment of the distal fragment: six signed clinical degrees of freedom.

A displacement ``D`` (4 x 4, in fracture-frame coordinates centred on the case origin)
carries the distal fragment from its neutral (anatomical) position to where it lies.
It is decomposed with rotations about x, then y, then z (``R = Rz(g) Ry(b) Rx(a)``) and
the translation of the origin, then given kneenav's clinical signs, the same meaning on
either side (``side_sign`` +1 right, -1 left; frame x points to the patient's right):

* ``x_mm`` **+lateral**, ``y_mm`` **+anterior**, ``z_mm`` **+proximal** (a shortening
  fragment moved up is positive);
* ``flexion_extension_deg`` **+extension**: the distal end of the fragment moved
  anterior (``+a``);
* ``varus_valgus_deg`` **+varus**: the distal end moved medial (``side_sign * b``);
* ``rotation_deg`` **+external**: the fragment's anterior side turned lateral
  (``-side_sign * g``).

The paper's equations use acos and lose the sign; these are signed and round-trip exactly
(:func:`displacement` is the inverse of :func:`decompose`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import KneenavError
from ..transforms import as_transform, is_rigid

__all__ = ["DOF", "LABELS", "TOLERANCES", "Malalignment", "decompose", "displacement",
           "side_sign", "recentre", "shortest_turn_deg"]

DOF = ("x_mm", "y_mm", "z_mm", "flexion_extension_deg", "varus_valgus_deg", "rotation_deg")

LABELS = {
    "x_mm": "ML translation (mm, +lateral)",
    "y_mm": "AP translation (mm, +anterior)",
    "z_mm": "axial translation (mm, +proximal)",
    "flexion_extension_deg": "flexion/extension (deg, +extension)",
    "varus_valgus_deg": "varus/valgus (deg, +varus)",
    "rotation_deg": "periaxial rotation (deg, +external)",
    "leg_length_mm": "leg length (mm, missing bone length)",
}

#: clinical tolerances (Crookshank et al.): an absolute value at most this is acceptable
TOLERANCES = {
    "x_mm": 10.0,
    "y_mm": 10.0,
    "z_mm": 10.0,
    "flexion_extension_deg": 10.0,
    "varus_valgus_deg": 5.0,
    "rotation_deg": 15.0,
    "leg_length_mm": 10.0,
}


def shortest_turn_deg(d):
    """An angle difference (deg; a number, array or pandas Series) as the shortest turn,
    within [-180, 180): -175 against 170 is 15 deg off, not -345."""
    return (d + 180.0) % 360.0 - 180.0


def side_sign(side: str) -> float:
    if side not in ("left", "right"):
        raise KneenavError(f"side must be 'left' or 'right', got {side!r}")
    return 1.0 if side == "right" else -1.0


@dataclass(frozen=True)
class Malalignment:
    """The six signed DOF of the distal fragment (mm, deg; signs in the module doc)."""

    x_mm: float
    y_mm: float
    z_mm: float
    flexion_extension_deg: float
    varus_valgus_deg: float
    rotation_deg: float

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> Malalignment:
        missing = [k for k in DOF if k not in d]
        if missing:
            raise KneenavError(f"malalignment record is missing {missing}")
        vals = {k: float(d[k]) for k in DOF}
        if not all(np.isfinite(list(vals.values()))):
            raise KneenavError("malalignment values must be finite numbers")
        return cls(**vals)

    def minus(self, other: Malalignment) -> dict[str, float]:
        """Per-DOF difference ``self - other`` (the error of an estimate against truth)."""
        return {k: getattr(self, k) - getattr(other, k) for k in DOF}


def decompose(D, side: str) -> Malalignment:
    """The signed clinical DOF of a rigid displacement D (fracture frame, case origin)."""
    D = as_transform(D, name="distal displacement")
    if not is_rigid(D, tol=1e-5):
        raise KneenavError("the distal displacement must be rigid (a proper rotation); "
                           "remove any scaling before decomposing it")
    s = side_sign(side)
    a, b, g = Rotation.from_matrix(D[:3, :3]).as_euler("xyz", degrees=True)
    t = D[:3, 3]
    return Malalignment(
        x_mm=float(s * t[0]),
        y_mm=float(t[1]),
        z_mm=float(t[2]),
        flexion_extension_deg=float(a),
        varus_valgus_deg=float(s * b),
        rotation_deg=float(-s * g),
    )


def displacement(m: Malalignment, side: str) -> np.ndarray:
    """The 4 x 4 displacement (fracture frame, case origin) with these clinical DOF."""
    s = side_sign(side)
    R = Rotation.from_euler(
        "xyz", [m.flexion_extension_deg, s * m.varus_valgus_deg, -s * m.rotation_deg],
        degrees=True,
    ).as_matrix()
    D = np.eye(4)
    D[:3, :3] = R
    D[:3, 3] = [s * m.x_mm, m.y_mm, m.z_mm]
    return D


def recentre(D, origin) -> np.ndarray:
    """The same motion as D written in coordinates whose origin is ``origin``."""
    o = np.asarray(origin, float)
    T = np.eye(4)
    T[:3, 3] = o
    Ti = np.eye(4)
    Ti[:3, 3] = -o
    return Ti @ np.asarray(D, float) @ T
