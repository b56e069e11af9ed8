"""Femoral landmarks, the axes derived from them and the method's anatomical planes.

Frame convention (``FemurLandmarks.frame()``), identical for left and right femurs and
always right-handed:

* origin: the knee centre;
* +z: proximal, along the mechanical axis (knee centre -> hip centre);
* +y: anterior, Whiteside's AP axis (intercondylar notch -> deepest trochlear groove)
  projected into the transverse plane;
* +x = y x z: toward the **patient's right** -- lateral on a right femur, medial on a left.

Planes, exactly as the method defines them: the transverse plane is perpendicular to the
mechanical axis (normal +z); the frontal plane is perpendicular to the projected AP axis
(normal +y); the sagittal plane is perpendicular to both (normal +x).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np

from ..errors import KneenavError
from ..transforms import apply, apply_direction, as_point, as_transform

__all__ = ["FemurLandmarks", "POINT_FIELDS", "SIDES", "side_from_points"]

SIDES = ("left", "right")

#: landmark fields that are points (mm), in the order files list them
POINT_FIELDS = (
    "hip_center",
    "knee_center",
    "medial_epicondyle",
    "lateral_epicondyle",
    "medial_posterior_condyle",
    "lateral_posterior_condyle",
    "trochlear_groove",
    "intercondylar_notch",
    "anatomic_axis_point",
)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n < 1e-12:
        raise KneenavError("a landmark axis has zero length: two defining landmarks coincide")
    return v / n


def _vec(v, name) -> np.ndarray:
    return as_point(v, name=f"landmark {name}")


def side_from_points(hip, knee, medial_epicondyle, lateral_epicondyle, groove, notch,
                     min_fraction: float = 0.25) -> str | None:
    """'right', 'left' or None (ambiguous) from the landmark geometry alone; see
    :meth:`FemurLandmarks.geometric_side`."""
    P = [np.asarray(v, dtype=float) for v in (hip, knee, medial_epicondyle, lateral_epicondyle,
                                               groove, notch)]
    z, a = P[0] - P[1], P[4] - P[5]
    nz = float(np.linalg.norm(z))
    if not np.isfinite(nz) or nz < 1e-9:
        return None
    z = z / nz
    y = a - np.dot(a, z) * z
    ny = float(np.linalg.norm(y))
    if not np.isfinite(ny) or ny < 1e-9:
        return None
    x = np.cross(y / ny, z)
    e = P[3] - P[2]
    d = float(np.dot(e, x))
    if not np.isfinite(d) or abs(d) <= min_fraction * float(np.linalg.norm(e)):
        return None
    return "right" if d > 0 else "left"


@dataclass(frozen=True, eq=False)
class FemurLandmarks:
    """Landmarks of one femur, in millimetres, in that femur's mesh coordinates.

    ``knee_center`` is the point where the mechanical axis meets the distal articular
    surface (between the condyles, at the top of the intercondylar notch); the detector
    documents exactly how it locates it. ``anatomic_axis_direction`` is a unit vector
    pointing proximally along the diaphysis. ``ml_width_mm`` and ``ap_depth_mm`` are the
    distal femur's dimensions in the transverse plane.
    """

    side: str
    hip_center: np.ndarray
    knee_center: np.ndarray
    medial_epicondyle: np.ndarray
    lateral_epicondyle: np.ndarray
    medial_posterior_condyle: np.ndarray
    lateral_posterior_condyle: np.ndarray
    trochlear_groove: np.ndarray
    intercondylar_notch: np.ndarray
    anatomic_axis_point: np.ndarray
    anatomic_axis_direction: np.ndarray
    ml_width_mm: float
    ap_depth_mm: float
    #: detection diagnostics (head radius, fit residuals, ...), free-form numbers
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.side not in SIDES:
            raise KneenavError(f"side must be 'left' or 'right', got {self.side!r}")
        for name in POINT_FIELDS:
            object.__setattr__(self, name, _vec(getattr(self, name), name))
        object.__setattr__(
            self, "anatomic_axis_direction",
            _unit(_vec(self.anatomic_axis_direction, "anatomic_axis_direction")),
        )
        for name in ("ml_width_mm", "ap_depth_mm"):
            raw = getattr(self, name)
            if not isinstance(raw, (int, float, np.integer, np.floating)) or isinstance(
                raw, (bool, np.bool_)
            ):
                raise KneenavError(
                    f"{name} must be a positive length in mm (a number), got {raw!r}"
                )
            v = float(raw)
            if not np.isfinite(v) or v <= 0:
                raise KneenavError(f"{name} must be a positive length in mm, got {v}")
            object.__setattr__(self, name, v)
        if not isinstance(self.info, dict):
            raise KneenavError(
                f"info must be a dict of diagnostics, got {type(self.info).__name__}"
            )
        geo = self.geometric_side()
        if geo is not None and geo != self.side:
            d = float(np.dot(self.lateral_epicondyle - self.medial_epicondyle, self.frame()[:3, 0]))
            raise KneenavError(
                f"landmarks say side={self.side!r} but their geometry is a {geo} femur: the "
                f"lateral epicondyle lies {abs(d):.0f} mm to the patient's {geo} of the medial "
                "one (frame from the hip centre, knee centre and AP axis); correct the side, or "
                "check for swapped epicondyles or a mirrored mesh"
            )

    # ----------------------------------------------------------------- side
    def geometric_side(self, min_fraction: float = 0.25) -> str | None:
        """The side the geometry says: 'right' when the lateral epicondyle lies toward the
        patient's right of the medial one in the frame of the hip centre, knee centre and
        AP axis (frame +x), else 'left'. None when the epicondylar axis is within
        ``min_fraction`` (of its length) of perpendicular to +x: too ambiguous to tell.
        """
        return side_from_points(
            self.hip_center, self.knee_center, self.medial_epicondyle, self.lateral_epicondyle,
            self.trochlear_groove, self.intercondylar_notch, min_fraction,
        )

    # ----------------------------------------------------------------- axes
    @property
    def side_sign(self) -> float:
        """+1 for a right femur, -1 for a left: multiply frame x by this to point lateral."""
        return 1.0 if self.side == "right" else -1.0

    @property
    def mechanical_axis(self) -> np.ndarray:
        """Unit vector knee centre -> hip centre (proximal)."""
        return _unit(self.hip_center - self.knee_center)

    @property
    def ap_axis_raw(self) -> np.ndarray:
        """Whiteside's line, unprojected: notch -> trochlear groove (anterior)."""
        return _unit(self.trochlear_groove - self.intercondylar_notch)

    @property
    def ap_axis(self) -> np.ndarray:
        """Whiteside's AP axis projected into the transverse plane (unit, anterior)."""
        z = self.mechanical_axis
        a = self.ap_axis_raw
        return _unit(a - np.dot(a, z) * z)

    @property
    def epicondylar_axis(self) -> np.ndarray:
        """Unit vector medial -> lateral epicondyle."""
        return _unit(self.lateral_epicondyle - self.medial_epicondyle)

    @property
    def posterior_condylar_axis(self) -> np.ndarray:
        """Unit vector medial -> lateral posterior condyle."""
        return _unit(self.lateral_posterior_condyle - self.medial_posterior_condyle)

    @property
    def lateral_direction(self) -> np.ndarray:
        """Unit vector pointing lateral, in the transverse plane."""
        return self.side_sign * self.frame()[:3, 0]

    # ----------------------------------------------------------------- planes
    @property
    def transverse_normal(self) -> np.ndarray:
        return self.mechanical_axis

    @property
    def frontal_normal(self) -> np.ndarray:
        return self.ap_axis

    @property
    def sagittal_normal(self) -> np.ndarray:
        """Normal of the sagittal plane: frame +x (toward the patient's right)."""
        return np.cross(self.ap_axis, self.mechanical_axis)

    def frame(self) -> np.ndarray:
        """4 x 4 anatomical frame -> mesh coordinates (columns x, y, z, origin); see module doc."""
        z = self.mechanical_axis
        y = self.ap_axis
        x = np.cross(y, z)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, self.knee_center
        return T

    def to_frame(self, points) -> np.ndarray:
        """Express mesh-coordinate points (mm) in the anatomical frame."""
        F = self.frame()
        return (np.asarray(points, dtype=float) - F[:3, 3]) @ F[:3, :3]

    # ----------------------------------------------------------------- measures
    @property
    def mechanical_anatomic_angle_deg(self) -> float:
        """Angle (deg) between the mechanical and anatomic axes (typically 3-9 deg)."""
        c = np.clip(np.dot(self.mechanical_axis, self.anatomic_axis_direction), -1, 1)
        return float(np.degrees(np.arccos(c)))

    @property
    def epicondylar_width_mm(self) -> float:
        return float(np.linalg.norm(self.lateral_epicondyle - self.medial_epicondyle))

    # ----------------------------------------------------------------- transforms
    def transformed(self, T) -> FemurLandmarks:
        """Landmarks carried through a rigid or affine 4 x 4 T.

        Points map as points; the anatomic axis direction maps by the linear part and is
        renormalised; ML width and AP depth scale by the stretch T applies along the ML
        and AP directions. A reflecting T (det < 0) also flips the side.
        """
        T = as_transform(T)
        A = T[:3, :3]
        kw = {name: apply(T, getattr(self, name)[None])[0] for name in POINT_FIELDS}
        F = self.frame()
        ml_scale = float(np.linalg.norm(A @ F[:3, 0]))
        ap_scale = float(np.linalg.norm(A @ F[:3, 1]))
        side = self.side
        if np.linalg.det(A) < 0:
            side = "left" if side == "right" else "right"
        return replace(
            self,
            side=side,
            anatomic_axis_direction=apply_direction(T, self.anatomic_axis_direction[None])[0],
            ml_width_mm=self.ml_width_mm * ml_scale,
            ap_depth_mm=self.ap_depth_mm * ap_scale,
            info=dict(self.info),
            **kw,
        )

    # ----------------------------------------------------------------- serialisation
    def to_dict(self) -> dict:
        d = {"side": self.side}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                d[f.name] = [float(x) for x in v]
            elif f.name not in ("side",):
                d[f.name] = v if f.name == "info" else float(v)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> FemurLandmarks:
        if not isinstance(d, dict):
            raise KneenavError(f"a landmark record must be a JSON object, got {type(d).__name__}")
        names = {f.name for f in fields(cls)}
        missing = [n for n in names - {"info"} if n not in d]
        if missing:
            raise KneenavError(f"landmark record is missing {sorted(missing)}")
        return cls(**{k: v for k, v in d.items() if k in names})
