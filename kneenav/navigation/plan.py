"""Surgical plans defined on the atlas and carried into the patient (reference-marker) frame.

A plan is a set of named points, axes (a point and a direction) and planes (a point and a
normal), all in atlas coordinates (mm). ``transfer_plan(plan, T)`` maps it through the
atlas -> patient transform: points as points, axis directions by the linear part, plane
normals by the *inverse transpose* of the linear part -- under an affine (scaling,
shearing) transform that is what keeps a mapped plane's points on the mapped plane.

A plane may instead be *anchored*: defined as ``depth_mm`` along its normal from an
``anchor`` point. The distal resection is one: its depth is the implant's thickness,
proximal to the most distal condyle point, and must stay that many millimetres in the
patient however the atlas is stretched. Transfer maps the anchor as a point and the normal
by the inverse transpose, then places the plane ``depth_mm`` from the mapped anchor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import KneenavError
from ..transforms import apply, apply_direction, apply_normal, as_point, as_transform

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
    return as_point(v, name=what)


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
    """A plane through ``point`` with unit ``normal`` (e.g. a resection plane).

    Anchored (``anchor`` and ``depth_mm`` given): the plane lies ``depth_mm`` along the
    normal from ``anchor`` (the point must agree), and :func:`transfer_plan` keeps that depth
    in millimetres instead of stretching it with the transform.
    """

    name: str
    point: np.ndarray
    normal: np.ndarray
    anchor: np.ndarray | None = None
    depth_mm: float | None = None

    def __post_init__(self):
        what = f"plan plane {self.name!r}"
        object.__setattr__(self, "point", _vec3(self.point, f"{what} point"))
        object.__setattr__(self, "normal", _unit3(self.normal, f"{what} normal"))
        if (self.anchor is None) != (self.depth_mm is None):
            raise KneenavError(f"{what}: give both anchor and depth_mm, or neither")
        if self.anchor is not None:
            object.__setattr__(self, "anchor", _vec3(self.anchor, f"{what} anchor"))
            d = float(self.depth_mm)
            if not np.isfinite(d):
                raise KneenavError(f"{what}: depth_mm must be a finite number (mm), got {d}")
            object.__setattr__(self, "depth_mm", d)
            off = float((self.point - self.anchor) @ self.normal) - d
            if abs(off) > 1e-6 * max(1.0, float(np.linalg.norm(self.point - self.anchor))):
                raise KneenavError(
                    f"{what}: its point lies {d + off:.6g} mm from the anchor along the "
                    f"normal, not depth_mm={d:.6g}; move the point onto the plane"
                )

    def signed_distance(self, points) -> np.ndarray:
        """Signed distance (mm) of points from the plane, positive on the normal's side."""
        return (np.asarray(points, dtype=float) - self.point) @ self.normal

    def to_dict(self) -> dict:
        d = {
            "kind": "plane",
            "name": self.name,
            "point": self.point.tolist(),
            "normal": self.normal.tolist(),
        }
        if self.anchor is not None:
            d["anchor"], d["depth_mm"] = self.anchor.tolist(), self.depth_mm
        return d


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
                    items.append(PlanPlane(it["name"], it["point"], it["normal"],
                                           it.get("anchor"), it.get("depth_mm")))
                else:
                    raise KneenavError(f"unknown plan item kind {kind!r} (point, axis, plane)")
            return cls(tuple(items), frame=str(d.get("frame", "atlas")))
        except (KeyError, TypeError) as exc:
            raise KneenavError(f"not a kneenav surgical plan: {exc!r}") from None


def transfer_plan(plan: SurgicalPlan, T, *, frame: str = "patient") -> SurgicalPlan:
    """Carry every plan item through the 4 x 4 ``T`` (rigid or affine).

    Points map as points, axis directions by the linear part (renormalised), plane normals
    by the inverse transpose of the linear part (renormalised). An anchored plane keeps its
    ``depth_mm``: it is placed that far along the mapped normal from the mapped anchor, its
    point where the mapped line (atlas point, atlas normal) meets it -- for the distal
    resection, on the mapped mechanical axis. Every other plane maps exactly.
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
        elif it.anchor is None:
            out.append(PlanPlane(it.name, p, apply_normal(T, it.normal[None])[0]))
        else:
            n = apply_normal(T, it.normal[None])[0]
            a = apply(T, it.anchor[None])[0]
            q = a + it.depth_mm * n  # on the plane, depth_mm (patient mm) from the anchor
            u = apply_direction(T, it.normal[None])[0]  # the normal line through the point
            p = p + ((q - p) @ n) / (u @ n) * u  # u . n > 0 for any invertible T
            out.append(PlanPlane(it.name, p, n, a, it.depth_mm))
    return SurgicalPlan(tuple(out), frame=frame)


def distal_resection_plane(
    landmarks, surface, depth_mm: float = DISTAL_RESECTION_MM, name: str = "distal_resection"
) -> PlanPlane:
    """Distal femoral resection: perpendicular to the mechanical axis, ``depth_mm`` proximal
    to the most distal point of the condyles (atlas coordinates). The normal points proximally
    and the plane point lies on the mechanical axis; the plane is anchored at that most distal
    point, so a transfer keeps the depth in millimetres (the implant's thickness)."""
    if not (np.isfinite(depth_mm) and 0 <= depth_mm <= 30):
        raise KneenavError(f"distal resection depth must be 0-30 mm, got {depth_mm}")
    z = landmarks.mechanical_axis
    V = getattr(surface, "vertices", None)
    if V is None:
        raise KneenavError("distal_resection_plane needs the atlas Surface")
    V = np.asarray(V, dtype=float)
    h = (V - landmarks.knee_center) @ z
    i = int(np.argmin(h))
    return PlanPlane(name, landmarks.knee_center + (h[i] + depth_mm) * z, z,
                     anchor=V[i], depth_mm=float(depth_mm))


def default_plan(atlas, depth_mm: float = DISTAL_RESECTION_MM) -> SurgicalPlan:
    """The atlas's standard plan: distal resection plane, mechanical / AP / epicondylar axes
    and the knee and hip centres."""
    from ..atlas import Atlas

    if not isinstance(atlas, Atlas):
        raise KneenavError(f"default_plan needs a kneenav Atlas (surface + landmarks), got "
                           f"{getattr(atlas, '__name__', type(atlas).__name__)}")
    if not (isinstance(depth_mm, (int, float)) and not isinstance(depth_mm, bool)
            and 0 <= depth_mm <= 40):
        raise KneenavError(f"resection depth must be 0-40 mm, got {depth_mm!r}")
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
