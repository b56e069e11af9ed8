"""The six parameters a fracture-reduction robot executes, in the frame the surgeon picks.

A reduction is the rigid motion ``T`` (4 x 4, CT patient coordinates LPS, mm) that carries
the distal fragment from its scanned pose to its reduced pose. The robot executes it as a
rotation about a pivot (the distal fracture surface's centre) followed by a translation:

- ``alpha``, ``beta``, ``gamma`` (deg): rotations about the frame's x, y, z axes, applied in
  that order about fixed axes (extrinsic x-y-z, ``R = Rz(gamma) Ry(beta) Rx(alpha)``);
- ``tx``, ``ty``, ``tz`` (mm): the pivot's displacement along the frame's axes.

Frames (:func:`patient_frame`, :func:`anatomical_frame`):

- ``patient``: the CT's own axes, x to the patient's left, y posterior, z superior (LPS);
- ``anatomical``: the bone's frame as everywhere in kneenav: z along the shaft towards the
  hip, y anterior (the CT's anterior made perpendicular to the shaft), x = y cross z,
  towards the patient's right.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import KneenavError
from ..transforms import as_point, as_transform, is_rigid

__all__ = ["RobotFrame", "RobotParameters", "patient_frame", "anatomical_frame",
           "robot_parameters"]


@dataclass(frozen=True, eq=False)
class RobotFrame:
    """Axes (3 x 3, columns x, y, z in LPS) and pivot (LPS mm) the robot works in."""

    name: str
    axes: np.ndarray
    pivot: np.ndarray

    def __post_init__(self) -> None:
        A = np.asarray(self.axes, float)
        if A.shape != (3, 3) or not np.allclose(A.T @ A, np.eye(3), atol=1e-6) \
                or np.linalg.det(A) < 0:
            raise KneenavError("robot frame axes must be a right-handed orthonormal 3 x 3")
        object.__setattr__(self, "axes", A)
        object.__setattr__(self, "pivot", as_point(self.pivot, name="robot pivot"))

    def to_dict(self) -> dict:
        """Pivot and axes, enough to rebuild the 4 x 4 from the six parameters."""
        return {"pivot": self.pivot.tolist(), "axes": self.axes.T.tolist(),
                "frame_convention": "axes: the frame's x, y, z as LPS unit vectors (rows); "
                "T = F @ [Rz(gamma) Ry(beta) Rx(alpha) | tx ty tz] @ inv(F), "
                "F = [x y z | pivot] (columns)"}

    @property
    def matrix(self) -> np.ndarray:
        """4 x 4 taking frame coordinates to LPS."""
        F = np.eye(4)
        F[:3, :3], F[:3, 3] = self.axes, self.pivot
        return F


def patient_frame(pivot) -> RobotFrame:
    """The CT's LPS axes about ``pivot``."""
    return RobotFrame("patient", np.eye(3), pivot)


def anatomical_frame(pivot, shaft_axis) -> RobotFrame:
    """z along ``shaft_axis`` (towards the hip), y anterior, x to the patient's right."""
    z = as_point(shaft_axis, name="shaft axis")
    z = z / np.linalg.norm(z)
    anterior = np.array([0.0, -1.0, 0.0])  # LPS: anterior is -y
    y = anterior - (anterior @ z) * z
    if np.linalg.norm(y) < 1e-3:
        raise KneenavError("the shaft axis runs antero-posteriorly; no anatomical frame")
    y /= np.linalg.norm(y)
    return RobotFrame("anatomical", np.column_stack([np.cross(y, z), y, z]), pivot)


@dataclass(frozen=True)
class RobotParameters:
    """Rotations (deg) about the frame's x, y, z, then the pivot's shift (mm)."""

    alpha: float
    beta: float
    gamma: float
    tx: float
    ty: float
    tz: float
    frame: str

    def to_dict(self) -> dict:
        return asdict(self)

    def transform(self, frame: RobotFrame) -> np.ndarray:
        """The 4 x 4 reduction (LPS) these parameters execute in ``frame``."""
        if frame.name != self.frame:
            raise KneenavError(f"parameters are in the {self.frame} frame, not {frame.name}")
        local = np.eye(4)
        local[:3, :3] = Rotation.from_euler("xyz", [self.alpha, self.beta, self.gamma],
                                            degrees=True).as_matrix()
        local[:3, 3] = [self.tx, self.ty, self.tz]
        F = frame.matrix
        return F @ local @ np.linalg.inv(F)


def robot_parameters(T, frame: RobotFrame) -> RobotParameters:
    """Decompose a rigid reduction ``T`` (LPS) into the robot's six parameters in ``frame``."""
    T = as_transform(T, name="reduction")
    if not is_rigid(T, tol=1e-5):
        raise KneenavError("a reduction must be a rigid motion (rotation and translation)")
    F = frame.matrix
    local = np.linalg.inv(F) @ T @ F
    a, b, g = Rotation.from_matrix(local[:3, :3]).as_euler("xyz", degrees=True)
    return RobotParameters(float(a), float(b), float(g), *map(float, local[:3, 3]),
                           frame=frame.name)
