"""What the surgeon sees: an accepted registration's atlas, points, plane and axes in the
patient (reference-marker) frame, for 3D Slicer (over OpenIGTLink or as files) and plots.

:func:`registration_scene` builds it from the points, the registration and the atlas;
:func:`session_scene` from a :class:`~kneenav.navigation.NavigationSession`, which refuses a
registration its verdict does not accept. Everything is in patient mm; a residual is the
signed distance (mm, + outside the bone) of a registered point from the atlas surface,
measured in the atlas as the verdict measures it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import KneenavError
from ..transforms import apply, as_points, as_transform
from .plan import PlanPlane, SurgicalPlan, default_plan, plane_matrix, transfer_plan

__all__ = ["Scene", "registration_scene", "session_scene", "point_residuals",
           "PLANE_HALF_SIZE_MM", "AP_AXIS_HALF_LENGTH_MM"]

#: half the side of the square drawn for the resection plane (mm)
PLANE_HALF_SIZE_MM = 40.0
#: the AP axis is drawn this far either side of the knee centre (mm)
AP_AXIS_HALF_LENGTH_MM = 30.0


@dataclass(frozen=True, eq=False)
class Scene:
    """An accepted registration shown in the patient frame (mm)."""

    atlas_to_patient: np.ndarray  #: 4 x 4, the inverse of the registration
    atlas_vertices: np.ndarray  #: atlas mesh mapped into the patient frame
    atlas_faces: np.ndarray  #: M x 3, wound outward (flipped for a mirrored patient)
    points: np.ndarray  #: N x 3 digitized points
    residual_mm: np.ndarray  #: N signed distances (+ outside) of the registered points
    labels: np.ndarray | None  #: N region names, or None
    plan: SurgicalPlan  #: the atlas's default plan in the patient frame
    resection: PlanPlane  #: the distal resection plane (patient frame)
    plane_corners: np.ndarray  #: 4 x 3 corners of a square on the plane, in order
    mechanical_axis: np.ndarray  #: 2 x 3 segment: knee centre -> hip centre
    ap_axis: np.ndarray  #: 2 x 3 segment through the knee centre along the AP axis

    @property
    def resection_matrix(self) -> np.ndarray:
        """Plane frame (origin on the plane, z = normal, x along the AP axis)."""
        return plane_matrix(self.resection, self.plan["ap_axis"].direction)

    def region_residuals(self) -> dict[str, np.ndarray]:
        """Residuals per region (all points under ``"all"`` when there are no labels)."""
        if self.labels is None:
            return {"all": self.residual_mm}
        return {str(r): self.residual_mm[self.labels == r] for r in dict.fromkeys(self.labels)}


def point_residuals(patient_to_atlas, points, surface) -> np.ndarray:
    """Signed distance (mm, + outside the bone) of each registered point from the atlas."""
    T = as_transform(patient_to_atlas, name="registration")
    return surface.signed_distance(apply(T, as_points(points, name="digitized points")))


def registration_scene(points, patient_to_atlas, atlas, labels=None,
                       plan: SurgicalPlan | None = None) -> Scene:
    """The scene of a registration ``patient_to_atlas`` (4 x 4) of ``points`` to ``atlas``
    (a kneenav Atlas with landmarks). The caller answers for the registration being accepted."""
    T = as_transform(patient_to_atlas, name="registration")
    P = as_points(points, name="digitized points")
    if labels is not None:
        labels = np.asarray(labels).astype(str)
        if labels.shape != (len(P),):
            raise KneenavError(f"{len(labels)} region labels for {len(P)} points")
    A2P = np.linalg.inv(T)
    F = np.asarray(atlas.surface.faces)
    if np.linalg.det(A2P[:3, :3]) < 0:  # a mirrored patient: keep the normals outward
        F = F[:, ::-1]
    plan = transfer_plan(default_plan(atlas) if plan is None else plan, A2P)
    plane = plan["distal_resection"]
    M = plane_matrix(plane, plan["ap_axis"].direction)
    h = PLANE_HALF_SIZE_MM
    corners = np.array([M[:3, 3] + sx * h * M[:3, 0] + sy * h * M[:3, 1]
                        for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    knee, hip, ap = plan["knee_center"].point, plan["hip_center"].point, plan["ap_axis"]
    d = AP_AXIS_HALF_LENGTH_MM * ap.direction
    return Scene(
        atlas_to_patient=A2P,
        atlas_vertices=apply(A2P, atlas.surface.vertices),
        atlas_faces=np.ascontiguousarray(F),
        points=P,
        residual_mm=point_residuals(T, P, atlas.surface),
        labels=labels,
        plan=plan,
        resection=plane,
        plane_corners=corners,
        mechanical_axis=np.array([knee, hip]),
        ap_axis=np.array([ap.point - d, ap.point + d]),
    )


def session_scene(session) -> Scene:
    """The scene of a session's current registration; KneenavError unless it is accepted."""
    reg = session._require_registration()
    return registration_scene(session.points(), reg.transform, session.atlas,
                              labels=session._labels())
