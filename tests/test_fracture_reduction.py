"""Fracture reduction: robot parameters round trip, contact measures, the whole chain on truth."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from conftest import femur_path

from kneenav import KneenavError, Surface
from kneenav.fracture.reduction import contact, fracture_surface, reduce_fracture, reduction_errors
from kneenav.fracture.robot import (
    RobotParameters,
    anatomical_frame,
    patient_frame,
    robot_parameters,
)
from kneenav.transforms import random_unit_vector, rotation_about_axis


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("which", ["patient", "anatomical"])
def test_robot_parameters_round_trip(seed, which):
    rng = np.random.default_rng(seed)
    pivot = rng.normal(scale=100, size=3)
    frame = (patient_frame(pivot) if which == "patient"
             else anatomical_frame(pivot, [0.1, -0.2, 1.0]))
    T = rotation_about_axis(random_unit_vector(rng), rng.uniform(1, 30), rng.normal(size=3) * 50)
    T[:3, 3] += rng.normal(scale=10, size=3)
    p = robot_parameters(T, frame)
    assert p.frame == which
    np.testing.assert_allclose(p.transform(frame), T, atol=1e-9)


def test_robot_parameters_mean_what_the_docs_say():
    pivot = np.array([10.0, 20.0, 30.0])
    T = rotation_about_axis([1.0, 0, 0], 7.0, pivot)
    T[:3, 3] += [1.0, 2.0, 3.0]
    p = robot_parameters(T, patient_frame(pivot))
    assert (p.alpha, p.beta, p.gamma) == pytest.approx((7.0, 0.0, 0.0))
    assert (p.tx, p.ty, p.tz) == pytest.approx((1.0, 2.0, 3.0))
    # anatomical frame of a shaft along LPS z: x = patient's right (-L), y = anterior (-P)
    f = anatomical_frame(pivot, [0, 0, 1.0])
    np.testing.assert_allclose(f.axes, np.diag([-1.0, -1.0, 1.0]), atol=1e-12)
    q = robot_parameters(T, f)
    assert q.alpha == pytest.approx(-7.0) and q.tz == pytest.approx(3.0)
    assert (q.tx, q.ty) == pytest.approx((-1.0, -2.0))


def test_robot_errors():
    with pytest.raises(KneenavError, match="rigid"):
        robot_parameters(np.diag([2.0, 1, 1, 1]), patient_frame([0, 0, 0]))
    with pytest.raises(KneenavError, match="antero-posteriorly"):
        anatomical_frame([0, 0, 0], [0, 1.0, 0])
    p = RobotParameters(0, 0, 0, 0, 0, 0, frame="patient")
    with pytest.raises(KneenavError, match="patient frame"):
        p.transform(anatomical_frame([0, 0, 0], [0, 0, 1.0]))


def test_contact_detects_a_constructed_overlap_and_a_gap():
    a = trimesh.creation.icosphere(4, 10.0)
    b = a.copy()
    b.apply_translation([19.0, 0, 0])  # the balls overlap by 1 mm
    r = contact(a, b)
    depth, deepest, gap = r.median_depth_mm, r.depth_mm, r.gap_mm
    assert r.overlap and deepest == pytest.approx(1.0, abs=0.1) and 0.2 < depth < 1.0 and gap == 0.0
    c = a.copy()
    c.apply_translation([22.5, 0, 0])  # 2.5 mm apart
    r = contact(a, c)
    depth, deepest, gap = r.median_depth_mm, r.depth_mm, r.gap_mm
    assert not r.overlap and depth == deepest == 0.0 and gap == pytest.approx(2.5, abs=0.01)


def test_no_fracture_surface_is_an_error():
    sphere = trimesh.creation.icosphere(2, 10.0)
    with pytest.raises(KneenavError, match="no fracture surface"):
        fracture_surface(sphere, [0, 0, 100.0], max_angle_deg=0.1)


@pytest.fixture(scope="module")
def case():
    from kneenav.anatomy import detect_landmarks
    from kneenav.ct.simulate import simulate_fracture

    s = Surface.load(femur_path("LHDL_CT_femur_r.ply"))
    return simulate_fracture(s, "transverse", "small", rng=np.random.default_rng(13),
                             voxel_mm=0.8, crop_mm=30, landmarks=detect_landmarks(s))


def test_reduction_recovers_the_truth(case):
    r = reduce_fracture(case.ct)
    err_mm, err_deg = reduction_errors(r.transform, case.reduction, r.distal_points)
    # measured on this case: 0.13 mm, 0.56 deg (0.21 mm, 0.53 deg before the symmetric
    # refinement); studies/ct_reduction.py has the 30 cases
    assert err_mm < 0.5 and err_deg < 1.0
    assert not r.flagged and r.interpenetration_mm <= 0.5
    assert r.accepted, r.verdict.summary()
    assert set(r.times_s) == {"fragments", "surfaces", "registration", "contact"}
    d = r.to_dict()
    assert d["verdict"]["status"] == "accepted" and d["policy"]["max_rms_mm"] == 0.65
    assert d["fit"]["distal_overlap"] > 0.5 and not d["fit"]["ambiguous"]
    np.testing.assert_allclose(d["transform"], r.transform)
    np.testing.assert_allclose(r.robot.transform(patient_frame(r.distal_points.mean(axis=0))),
                               r.transform, atol=1e-9)


def test_unbroken_bone_is_refused(case):
    from kneenav.volume import Volume

    a = case.ct.array.copy()
    a[case.labels.array == 2] = 40  # only the proximal fragment is left
    with pytest.raises(KneenavError, match="main fragment"):
        reduce_fracture(Volume(a, case.ct.spacing, case.ct.origin))
    with pytest.raises(KneenavError, match="frame"):
        reduce_fracture(case.ct, frame="robot")
