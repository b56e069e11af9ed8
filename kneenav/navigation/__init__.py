"""Intraoperative navigation: digitization sessions, kinematic hip centre, plan transfer and
an OpenIGTLink server for trackers and 3D Slicer. All coordinates are in the femur
reference marker's frame (mm) unless a name says otherwise."""

from .pivot import PivotResult, pivot_calibration
from .plan import (
    PlanAxis,
    PlanPlane,
    PlanPoint,
    SurgicalPlan,
    default_plan,
    distal_resection_plane,
    plane_matrix,
    transfer_plan,
)
from .session import (
    REGIONS,
    REQUIRED_REGIONS,
    NavigationSession,
    QualityReport,
    RegionQuality,
    VerifyResult,
)
from .stylus import StylusCalibration, calibrate_stylus

__all__ = [
    "NavigationSession",
    "PivotResult",
    "PlanAxis",
    "PlanPlane",
    "PlanPoint",
    "QualityReport",
    "REGIONS",
    "REQUIRED_REGIONS",
    "RegionQuality",
    "StylusCalibration",
    "SurgicalPlan",
    "VerifyResult",
    "calibrate_stylus",
    "default_plan",
    "distal_resection_plane",
    "pivot_calibration",
    "plane_matrix",
    "transfer_plan",
]
