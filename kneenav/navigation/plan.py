"""Surgical plans defined on the atlas and carried into the patient (reference-marker) frame.

A plan is a set of named points, axes (a point and a direction) and planes (a point and a
normal), all in atlas coordinates (mm). ``transfer_plan(plan, T)`` maps it through the
atlas -> patient transform: points as points, axis directions by the linear part, plane
normals by the *inverse transpose* of the linear part -- under an affine (scaling,
shearing) transform that is what keeps a mapped plane's points on the mapped plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import KneenavError
from ..transforms import apply, apply_direction, apply_normal, as_transform

__all__ = [
    "PlanPoint",
    "PlanAxis",
    "PlanPlane",
    "SurgicalPlan",
    "transfer_plan",
    "default_plan",
    "distal_resection_plane",
    "plane_matrix",
    "DISTAL_RESECTION_MM",
]

#: default distal femoral resection depth, proximal to the most distal condyle (mm)
DISTAL_RESECTION_MM = 9.0


def _vec3(v, what: str) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise KneenavError(f"{what} must be 3 finite numbers (mm); got {v!r}")
    return a


def _unit3(v, what: str) -> np.ndarray:
    a = _vec3(v, what)
    n = np.linalg.norm(a)
    if n < 1e-12:
        raise KneenavError(f"{what} must be a non-zero direction")
    return a / n


@dataclass(frozen=True, eq=False)
class PlanPoint:
    name: str
    point: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "point", _vec3(self.point, f"plan point {self.name!r}"))

    def to_dict(self) -> dict:
        return {"kind": "point", "name": self.name, "point": self.point.tolist()}


@dataclass(frozen=True, eq=False)
class PlanAxis:
    """A line through ``point`` along unit ``direction`` (e.g. the AP axis for rotation)."""

    name: str
    point: np.ndarray
    direction: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "point", _vec3(self.point, f"plan axis {self.name!r} point"))
        object.__setattr__(
            self, "direction", _unit3(self.direction, f"plan axis {self.name!r} direction")
        )

    def to_dict(self) -> dict:
        return {
            "kind": "axis",
            "name": self.name,
            "point": self.point.tolist(),
            "direction": self.direction.tolist(),
        }


@dataclass(frozen=True, eq=False)
class PlanPlane:
    """A plane through ``point`` with unit ``normal`` (e.g. a resection plane)."""

    name: str
    point: np.ndarray
    normal: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "point", _vec3(self.point, f"plan plane {self.name!r} point"))
        object.__setattr__(self, "normal", _unit3(self.normal, f"plan plane {self.name!r} normal"))

    def signed_distance(self, points) -> np.ndarray:
        """Signed distance (mm) of points from the plane, positive on the normal's side."""
        return (np.asarray(points, dtype=float) - self.point) @ self.normal

    def to_dict(self) -> dict:
        return {
            "kind": "plane",
            "name": self.name,
            "point": self.point.tolist(),
            "normal": self.normal.tolist(),
        }


PlanItem = PlanPoint | PlanAxis | PlanPlane


@dataclass(frozen=True, eq=False)
class SurgicalPlan:
    """Named plan items in one coordinate frame (``frame``: "atlas" or "patient")."""

    items: tuple
    frame: str = "atlas"

    def __post_init__(self):
        items = tuple(self.items)
        for it in items:
            if not isinstance(it, PlanPoint | PlanAxis | PlanPlane):
                raise KneenavError(
                    f"plan items must be PlanPoint, PlanAxis or PlanPlane; got {type(it).__name__}"
                )
        names = [it.name for it in items]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise KneenavError(f"plan item names must be unique; repeated: {dup}")
        object.__setattr__(self, "items", items)

    def __getitem__(self, name: str):
        for it in self.items:
            if it.name == name:
                return it
        raise KneenavError(f"the plan has no item {name!r}; it has {[i.name for i in self.items]}")

    @property
    def names(self) -> list[str]:
        return [it.name for it in self.items]

    def to_dict(self) -> dict:
        return {"frame": self.frame, "items": [it.to_dict() for it in self.items]}

    @classmethod
    def from_dict(cls, d: dict) -> SurgicalPlan:
        try:
            items = []
            for it in d["items"]:
                kind = it["kind"]
                if kind == "point":
                    items.append(PlanPoint(it["name"], it["point"]))
                elif kind == "axis":
                    items.append(PlanAxis(it["name"], it["point"], it["direction"]))
                elif kind == "plane":
                    items.append(PlanPlane(it["name"], it["point"], it["normal"]))
                else:
                    raise KneenavError(f"unknown plan item kind {kind!r} (point, axis, plane)")
            return cls(tuple(items), frame=str(d.get("frame", "atlas")))
        except (KeyError, TypeError) as exc:
            raise KneenavError(f"not a kneenav surgical plan: {exc!r}") from None


def transfer_plan(plan: SurgicalPlan, T, *, frame: str = "patient") -> SurgicalPlan:
    """Carry every plan item through the 4 x 4 ``T`` (rigid or affine).

    Points map as points, axis directions by the linear part (renormalised), plane normals
    by the inverse transpose of the linear part (renormalised).
    """
    if not isinstance(plan, SurgicalPlan):
        raise KneenavError(f"expected a SurgicalPlan, got {type(plan).__name__}")
    T = as_transform(T, name="plan transfer transform")
    out = []
    for it in plan.items:
        p = apply(T, it.point[None])[0]
        if isinstance(it, PlanPoint):
            out.append(PlanPoint(it.name, p))
        elif isinstance(it, PlanAxis):
            out.append(PlanAxis(it.name, p, apply_direction(T, it.direction[None])[0]))
        else:
            out.append(PlanPlane(it.name, p, apply_normal(T, it.normal[None])[0]))
    return SurgicalPlan(tuple(out), frame=frame)


def distal_resection_plane(
    landmarks, surface, depth_mm: float = DISTAL_RESECTION_MM, name: str = "distal_resection"
) -> PlanPlane:
    """Distal femoral resection: perpendicular to the mechanical axis, ``depth_mm`` proximal
    to the most distal point of the condyles (atlas coordinates). The normal points proximally
    and the plane point lies on the mechanical axis."""
    if not (np.isfinite(depth_mm) and 0 <= depth_mm <= 30):
        raise KneenavError(f"distal resection depth must be 0-30 mm, got {depth_mm}")
    z = landmarks.mechanical_axis
    V = getattr(surface, "vertices", None)
    if V is None:
        raise KneenavError("distal_resection_plane needs the atlas Surface")
    h = (np.asarray(V) - landmarks.knee_center) @ z
    most_distal = float(h.min())
    return PlanPlane(name, landmarks.knee_center + (most_distal + depth_mm) * z, z)


def default_plan(atlas, depth_mm: float = DISTAL_RESECTION_MM) -> SurgicalPlan:
    """The atlas's standard plan: distal resection plane, mechanical / AP / epicondylar axes
    and the knee and hip centres."""
    lm = atlas.require_landmarks()
    return SurgicalPlan(
        (
            distal_resection_plane(lm, atlas.surface, depth_mm),
            PlanAxis("mechanical_axis", lm.knee_center, lm.mechanical_axis),
            PlanAxis("ap_axis", lm.knee_center, lm.ap_axis),
            PlanAxis("epicondylar_axis", lm.medial_epicondyle, lm.epicondylar_axis),
            PlanPoint("knee_center", lm.knee_center),
            PlanPoint("hip_center", lm.hip_center),
        )
    )


def plane_matrix(plane: PlanPlane, in_plane_hint=None) -> np.ndarray:
    """A rigid 4 x 4 whose origin is the plane point and whose z column is the plane normal,
    for display (3D Slicer shows a plane as a transformed model or markups plane).
    ``in_plane_hint`` (e.g. the AP axis) fixes the x column's direction within the plane."""
    z = plane.normal
    h = np.array([1.0, 0.0, 0.0]) if in_plane_hint is None else _unit3(in_plane_hint, "hint")
    x = h - np.dot(h, z) * z
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, 1.0, 0.0]) - z[1] * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    M = np.eye(4)
    M[:3, 0], M[:3, 1], M[:3, 2], M[:3, 3] = x, y, z, plane.point
    return M
