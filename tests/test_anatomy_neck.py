"""The femoral neck axis and femoral version measured on the bone surface."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import femur_path
from scipy.spatial.transform import Rotation

from kneenav import KneenavError, Surface
from kneenav.anatomy.detection import detect_landmarks
from kneenav.anatomy.mirror import mirror
from kneenav.anatomy.neck import (
    NECK_SHAFT_RANGE_DEG,
    femoral_neck,
    femoral_version_deg,
)
from kneenav.cohort.synthetic import deform_landmarks, deform_points

NAMES = ("LHDL_CT_femur_r.ply", "MC22_femur_r.ply", "MC22_femur_l.ply")
_CACHE: dict = {}


def _femur(name):
    if name not in _CACHE:
        s = Surface.load(femur_path(name))
        _CACHE[name] = (s, detect_landmarks(s))
    return _CACHE[name]


def _twisted(surface, lm, theta_deg):
    """The femur with its proximal half turned by theta about the anatomic axis (right-hand,
    +z proximal), blended smoothly over the mid-shaft; landmarks carried."""
    a = np.asarray(lm.anatomic_axis_point, float)
    z = lm.anatomic_axis_direction / np.linalg.norm(lm.anatomic_axis_direction)
    h_knee = (lm.knee_center - a) @ z
    h_hip = (lm.hip_center - a) @ z

    def twist(P):
        P = np.atleast_2d(P)
        t = np.clip(((P - a) @ z - h_knee) / (h_hip - h_knee), 0, 1)
        w = np.clip((t - 0.35) / 0.3, 0, 1)
        w = w * w * (3 - 2 * w)
        out = np.empty_like(P)
        for i, (p, wi) in enumerate(zip(P, w, strict=True)):
            R = Rotation.from_rotvec(np.radians(theta_deg) * wi * z).as_matrix()
            out[i] = a + R @ (p - a)
        return out

    m = surface.mesh.copy()
    m.vertices = twist(m.vertices)
    return Surface.from_mesh(m), replace(lm, hip_center=twist(lm.hip_center)[0])


@pytest.mark.parametrize("name", NAMES)
def test_real_femurs_have_a_plausible_neck(name):
    s, lm = _femur(name)
    neck = femoral_neck(s, lm)
    lo, hi = NECK_SHAFT_RANGE_DEG
    assert 115 < neck.neck_shaft_angle_deg < 145  # normal adult range, within the check's
    assert lo < neck.neck_shaft_angle_deg < hi
    assert 18 < neck.head_radius_mm < 28
    assert neck.isthmus_area_mm2 < 0.6 * np.pi * neck.head_radius_mm**2
    assert -10 < femoral_version_deg(s, lm, neck) < 35


@pytest.mark.parametrize("name", ["LHDL_CT_femur_r.ply", "MC22_femur_l.ply"])
@pytest.mark.parametrize("theta", [-20.0, 12.0])
def test_version_follows_a_known_torsion_about_the_shaft(name, theta):
    s, lm = _femur(name)
    v0 = femoral_version_deg(s, lm)
    st, lt = _twisted(s, lm, theta)
    # turning the proximal femur right-handed about +z turns a right neck posteriorly
    assert femoral_version_deg(st, lt) - v0 == pytest.approx(-lm.side_sign * theta, abs=0.1)


@pytest.mark.parametrize("tau", [-15.0, 15.0])
def test_version_follows_the_synthetic_cohorts_torsion(tau):
    """Regression: the landmark proxy (head centre against the shaft axis) moved by 11 of
    15 deg of torsion, and by -36 once the shaft was also bowed."""
    s, lm = _femur("LHDL_CT_femur_r.ply")

    def version(params):
        m = s.mesh.copy()
        m.vertices = deform_points(m.vertices, params, lm)
        return femoral_version_deg(Surface.from_mesh(m), deform_landmarks(lm, params))

    for extra in ({}, {"anterior_bow_mm": 6.0, "lateral_bow_mm": -3.0, "size_scale": 0.08}):
        # (the bow alone tilts the shaft axis, and so the plane version is read in)
        got = version({"torsion_deg": tau, **extra}) - version(extra)
        # twisted about the mechanical axis, read about the anatomic one: within 1 deg
        assert got == pytest.approx(tau, abs=1.0)


def test_version_is_the_same_after_a_rigid_motion_and_for_the_mirrored_side():
    s, lm = _femur("LHDL_CT_femur_r.ply")
    v = femoral_version_deg(s, lm)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.4, -1.1, 2.0]).as_matrix()
    T[:3, 3] = [300.0, -40.0, 17.0]
    assert femoral_version_deg(s.transformed(T), lm.transformed(T)) == pytest.approx(v, abs=1e-3)
    sm, lmm, _ = mirror(s, lm)
    assert lmm.side == "left"
    assert femoral_version_deg(sm, lmm) == pytest.approx(v, abs=1e-3)


def test_redetected_landmarks_give_the_same_version_change():
    s, lm = _femur("MC22_femur_l.ply")
    st, _ = _twisted(s, lm, 10.0)
    got = femoral_version_deg(st, detect_landmarks(st)) - femoral_version_deg(s, lm)
    assert got == pytest.approx(10.0, abs=0.5)  # left: right-hand about +z is anterior


def test_a_femur_without_its_head_is_refused():
    s, lm = _femur("LHDL_CT_femur_r.ply")
    V = s.vertices
    u = lm.hip_center - lm.knee_center
    h = (V - lm.knee_center) @ (u / np.linalg.norm(u))
    keep = (h < 0.5 * np.linalg.norm(u))[s.faces].all(1)
    distal = Surface.from_mesh(s.mesh.submesh([np.flatnonzero(keep)], append=True))
    with pytest.raises(KneenavError, match="femoral head"):
        femoral_neck(distal, lm)


def _shifted(lm, dx_mm):
    """The landmarks moved along x, off their mesh."""
    T = np.eye(4)
    T[0, 3] = dx_mm
    return lm.transformed(T)


def test_landmarks_of_another_mesh_are_refused():
    s, lm = _femur("LHDL_CT_femur_r.ply")
    moved = _shifted(lm, 150.0)
    with pytest.raises(KneenavError, match="femoral head|hip centre"):
        femoral_neck(s, moved)
    with pytest.raises(KneenavError, match="femur mesh"):
        femoral_neck(np.zeros((10, 3)), lm)


def test_an_implausible_version_is_refused():
    """The posterior condyles turned 95 deg about the shaft: the version falls far outside."""
    s, lm = _femur("LHDL_CT_femur_r.ply")
    z = lm.anatomic_axis_direction / np.linalg.norm(lm.anatomic_axis_direction)
    R = Rotation.from_rotvec(np.radians(95.0) * z).as_matrix()
    c = lm.knee_center
    bad = replace(lm, medial_posterior_condyle=c + R @ (lm.medial_posterior_condyle - c),
                  lateral_posterior_condyle=c + R @ (lm.lateral_posterior_condyle - c))
    with pytest.raises(KneenavError, match="version"):
        femoral_version_deg(s, bad)


def test_the_landmarks_command_says_why_the_neck_was_not_measured():
    from kneenav.cli.landmarks import _neck_rows

    s, lm = _femur("LHDL_CT_femur_r.ply")
    moved = _shifted(lm, 150.0)
    (name, text), = _neck_rows(s, moved)
    assert name == "femoral neck" and text.startswith("not measured: ")
    assert [r[0] for r in _neck_rows(s, lm)] == ["neck-shaft angle",
                                                 "femoral version (anteversion +)"]
