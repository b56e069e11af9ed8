"""Navigation units: pivot calibration, plan transfer through affine transforms,
session persistence, quality rejection and error paths (no sockets)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from kneenav import KneenavError
from kneenav import transforms as tf
from kneenav.anatomy.mirror import mirror
from kneenav.navigation import (
    NavigationSession,
    PlanAxis,
    PlanPlane,
    PlanPoint,
    SurgicalPlan,
    default_plan,
    pivot_calibration,
    transfer_plan,
)
from kneenav.navigation import demo as sim
from kneenav.navigation.journal import load_state
from kneenav.navigation.session import MAX_ACCEPT_RMS_MM

HIP = np.array([12.0, -40.0, 430.0])


# ------------------------------------------------------------------ pivoting
def test_pivot_exact_recovers_hip_center():
    P = sim.circumduction_poses(HIP, 60, 25.0, 0.0, np.random.default_rng(1))
    r = pivot_calibration(P)
    assert np.linalg.norm(r.hip_center - HIP) < 1e-6
    assert r.rms_mm < 1e-6 and r.n_poses == 60 and r.angular_range_deg > 20


def test_pivot_noisy_within_2mm():
    for seed in range(3):
        P = sim.circumduction_poses(HIP, 300, 25.0, 0.3, np.random.default_rng(seed))
        r = pivot_calibration(P)
        assert np.linalg.norm(r.hip_center - HIP) < 2.0, seed
        assert 0.5 < r.rms_mm < 10


def test_pivot_degenerate_motion_errors():
    rng = np.random.default_rng(2)
    with pytest.raises(KneenavError, match="single axis"):
        pivot_calibration(sim.circumduction_poses(HIP, 100, 30.0, 0.0, rng, single_axis=True))
    with pytest.raises(KneenavError, match="circumduct the leg through a wider cone"):
        pivot_calibration(sim.circumduction_poses(HIP, 100, 5.0, 0.0, rng))
    with pytest.raises(KneenavError, match="at least 10"):
        pivot_calibration(sim.circumduction_poses(HIP, 5, 25.0, 0.0, rng))
    bad = sim.circumduction_poses(HIP, 50, 25.0, 0.0, rng)
    bad[3, 0, 0] = np.nan
    with pytest.raises(KneenavError, match="NaN"):
        pivot_calibration(bad)
    bad = sim.circumduction_poses(HIP, 50, 25.0, 0.0, rng)
    bad[:, :3, :3] *= 2.0
    with pytest.raises(KneenavError, match="not rigid"):
        pivot_calibration(bad)
    with pytest.raises(KneenavError, match=r"shape \(n, 4, 4\)"):
        pivot_calibration(np.zeros((10, 3, 3)))


def test_pivot_refuses_transposed_or_mirrored_femur_poses():
    P = sim.circumduction_poses(HIP, 60, 25.0, 0.0, np.random.default_rng(4))
    # column-major: the rotation block (R^T) is still orthonormal, the translation sits in
    # the bottom row; once this gave a hip centre at the marker origin
    with pytest.raises(KneenavError, match="pose 0 has bottom row.*column-major / transposed"):
        pivot_calibration(P.transpose(0, 2, 1))
    mirrored = P.copy()
    mirrored[9, :3, 2] *= -1  # orthonormal, det -1
    with pytest.raises(KneenavError, match="not rigid.*det \\+1, first pose 9"):
        pivot_calibration(mirrored)


# ------------------------------------------------------------------ plan transfer
def test_plane_transfer_through_affine_uses_inverse_transpose():
    rng = np.random.default_rng(3)
    A = np.diag([1.15, 0.9, 1.05]) + 0.08 * rng.normal(size=(3, 3))
    T = tf.from_rotation_translation(A, [5.0, -3.0, 20.0])
    plane = PlanPlane("cut", [1.0, 2.0, 3.0], [0.2, 0.3, 0.93])
    axis = PlanAxis("ap", [0.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    plan = SurgicalPlan((plane, axis, PlanPoint("k", [1.0, 1.0, 1.0])))
    out = transfer_plan(plan, T)
    # points of the atlas plane must land on the transferred plane
    u = np.cross(plane.normal, [1.0, 0, 0])
    v = np.cross(plane.normal, u)
    on = plane.point + rng.normal(size=(20, 1)) * u + rng.normal(size=(20, 1)) * v
    assert np.abs(out["cut"].signed_distance(tf.apply(T, on))).max() < 1e-9
    # mapping the normal like a direction would be wrong under this shear
    naive = tf.apply_direction(T, plane.normal[None])[0]
    assert np.abs((tf.apply(T, on) - out["cut"].point) @ naive).max() > 0.1
    assert np.allclose(out["ap"].direction, tf.apply_direction(T, [[0, 1, 0]])[0])
    assert np.allclose(out["k"].point, tf.apply(T, [[1.0, 1.0, 1.0]])[0])
    assert out.frame == "patient"
    assert SurgicalPlan.from_dict(json.loads(json.dumps(out.to_dict()))).names == out.names


def test_resection_depth_stays_in_patient_mm_through_an_affine(atlas):
    plan = default_plan(atlas)
    cut = plan["distal_resection"]
    V = atlas.surface.vertices
    assert np.allclose(cut.anchor, V[np.argmin(V @ cut.normal)])  # the most distal point
    rng = np.random.default_rng(8)
    R = tf.rotation_about_axis([0.3, -0.5, 0.8], 40.0)[:3, :3]
    for A in (1.1 * R, R @ np.diag([1.1, 0.95, 1.08]) + 0.05 * rng.normal(size=(3, 3))):
        T = tf.from_rotation_translation(A, [30.0, -12.0, 150.0])
        out = transfer_plan(plan, T)["distal_resection"]
        a = tf.apply(T, cut.anchor[None])[0]
        assert np.allclose(out.anchor, a) and out.depth_mm == 9.0
        # the implant thickness: 9 mm proximal from the mapped distal-most point, not 9 x 1.1
        assert out.signed_distance(a[None])[0] == pytest.approx(-9.0, abs=0.01)
        assert np.allclose(out.normal, tf.apply_normal(T, cut.normal[None])[0])
        # the plane point stays on the mapped mechanical axis
        k = tf.apply(T, atlas.landmarks.knee_center[None])[0]
        ax = tf.apply_direction(T, atlas.landmarks.mechanical_axis[None])[0]
        off = out.point - k
        assert np.linalg.norm(off - (off @ ax) * ax) < 1e-6
        # transferring back gives the atlas plane (its point may slide within it under a
        # shear); the plan survives JSON
        back = transfer_plan(transfer_plan(plan, T), np.linalg.inv(T))["distal_resection"]
        assert np.allclose(back.normal, cut.normal) and np.allclose(back.anchor, cut.anchor)
        assert abs(back.signed_distance(cut.point[None])[0]) < 1e-9
        rt = SurgicalPlan.from_dict(json.loads(json.dumps(transfer_plan(plan, T).to_dict())))
        assert np.allclose(rt["distal_resection"].anchor, a)
    with pytest.raises(KneenavError, match="both anchor and depth_mm"):
        PlanPlane("p", [0, 0, 9], [0, 0, 1], anchor=[0, 0, 0])
    with pytest.raises(KneenavError, match="not depth_mm"):
        PlanPlane("p", [0, 0, 5], [0, 0, 1], anchor=[0, 0, 0], depth_mm=9.0)


def test_plan_errors():
    with pytest.raises(KneenavError, match="unique"):
        SurgicalPlan((PlanPoint("a", [0, 0, 0]), PlanPoint("a", [1, 0, 0])))
    with pytest.raises(KneenavError, match="non-zero"):
        PlanPlane("p", [0, 0, 0], [0, 0, 0])
    with pytest.raises(KneenavError, match="finite"):
        PlanPoint("p", [np.nan, 0, 0])
    with pytest.raises(KneenavError, match="no item"):
        SurgicalPlan(())["x"]


# ------------------------------------------------------------------ sessions
@pytest.fixture(scope="module")
def atlas():
    return sim.demo_atlas()


@pytest.fixture(scope="module")
def patient():
    return sim.simulated_patient(7)


def _fill(s, patient, rng, regions=None):
    sim.simulate_digitization(s, patient, rng, regions)


def test_resection_plane_is_9mm_above_the_most_distal_condyle(atlas):
    lm = atlas.landmarks
    s = NavigationSession(atlas, "right")
    plane = s.default_plan()["distal_resection"]
    assert np.allclose(plane.normal, lm.mechanical_axis)
    h = (atlas.surface.vertices - plane.point) @ plane.normal
    assert h.min() == pytest.approx(-9.0, abs=1e-9)


def test_persistence_round_trip_and_crash_reopen(tmp_path, atlas, patient):
    rng = np.random.default_rng(0)
    f = tmp_path / "s.json"
    s = NavigationSession(atlas, "right", f)
    _fill(s, patient, rng)
    s.register()
    d = load_state(f)  # journaled after every change, no explicit save
    assert d["kneenav_version"] and d["revision"] == s.revision
    r = NavigationSession.open(f, atlas)
    assert r.to_dict() == s.to_dict()
    assert np.array_equal(r.points(), s.points())
    assert np.array_equal(r.registration.transform, s.registration.transform)
    assert r.quality().to_dict() == s.quality().to_dict()
    with pytest.raises(KneenavError, match="already exists"):
        NavigationSession(atlas, "right", f)
    other = sim.Atlas(atlas.surface.transformed(tf.rotation_about_axis([0, 0, 1], 1.0)),
                      atlas.landmarks, "other")
    with pytest.raises(KneenavError, match="atlas"):
        NavigationSession.open(f, other)
    f.write_text("{not json")
    with pytest.raises(KneenavError, match="not valid JSON"):
        NavigationSession.open(f, atlas)
    f.write_text(json.dumps({"format": "something else"}))
    with pytest.raises(KneenavError, match="not a kneenav navigation session"):
        NavigationSession.open(f, atlas)


def test_register_quality_verify_transfer(atlas, patient):
    rng = np.random.default_rng(1)
    s = NavigationSession(atlas, "right")
    assert not s.quality().accepted and s.quality().reasons == ("not registered",)
    _fill(s, patient, rng)
    res = s.register()
    q = s.quality()
    assert q.accepted, q.summary()
    # atlas LHDL vs patient MC22 on the anatomy regions: 1.04-1.13 mm RMS over seeds 0-11
    # (the anterior shaft region fits worst, ~1.6 mm: inter-subject shape, not noise)
    assert res.rms < 1.25 and q.inlier_fraction > 0.95
    assert set(q.regions) == set(sim.DEMO_REGIONS)
    # warm start when points are added
    s.add_points("anterior", sim.digitize_regions(patient, {"anterior": 20}, 0.3, rng)["anterior"])
    assert not s.quality().accepted and "register again" in s.quality().reasons[-1]
    s.register()
    assert s.registration_info["start"] == "warm" and s.quality().accepted
    # verify: a point on the bone is ~0 mm away, one 5 mm off the surface is ~+5 mm
    lat = patient.to_reference(patient.landmarks.lateral_epicondyle[None])[0]
    v = s.verify(lat)
    assert abs(v.signed_distance_mm) < 3.0 and v.nearest_landmark == "lateral_epicondyle"
    T = s.atlas_to_patient()
    c = atlas.surface.closest(s.registration.apply(lat[None]))
    out = tf.apply(T, c.points + 5.0 * c.normals)[0]
    assert s.verify(out).signed_distance_mm == pytest.approx(5.0, abs=0.6)
    # transfer: the distal resection plane in the patient, near the truth (a distal-only
    # affine fit to another femur carries the mechanical axis to within a few degrees:
    # 4.5-5.7 deg over seeds 0-12 with the anatomy regions, whose anterior region is the
    # shaft 30-60 mm above the knee centre)
    plane = s.transfer()["distal_resection"]
    truth = tf.apply_direction(patient.mesh_to_reference, patient.landmarks.mechanical_axis[None])
    assert np.degrees(np.arccos(np.clip(plane.normal @ truth[0], -1, 1))) < 6.5


def test_quality_rejects_one_region_and_thin_regions(atlas, patient):
    rng = np.random.default_rng(2)
    s = NavigationSession(atlas, "right")
    _fill(s, patient, rng, {"anterior": 200})
    s.register()  # the affine fit refuses one region itself: a refused stage, a rejection
    m = s.method_result
    assert m.stage("affine").status == "refused" and m.stage("rigid").status == "done"
    assert "affine ICP degenerated" in m.stage("affine").reason
    assert s.registration is m.rigid  # the refused affine keeps its rigid stage
    q = s.quality()
    assert not q.accepted and any("affine stage refused" in r for r in q.reasons)
    with pytest.raises(KneenavError, match="not accepted.*affine stage refused"):
        s.transfer()
    # a rigid fit of one region runs, with a low RMS, and the quality report rejects it
    s = NavigationSession(atlas, "right", model="rigid")
    _fill(s, patient, rng, {"anterior": 200})
    s.register()
    q = s.quality()
    assert not q.accepted and q.degenerate and q.rms_mm < MAX_ACCEPT_RMS_MM
    assert "missing regions" in " ".join(q.reasons) and "1 region" in " ".join(q.reasons)
    s2 = NavigationSession(atlas, "right")
    _fill(s2, patient, rng, {"anterior": 100, "medial": 100, "lateral": 100,
                             "posterior_medial_condyle": 5, "posterior_lateral_condyle": 100})
    s2.register()
    q2 = s2.quality()
    assert not q2.accepted and q2.thin_regions == ("posterior_medial_condyle",)


def test_quality_rejects_nonconverged_and_bad_fit(atlas, patient):
    rng = np.random.default_rng(3)
    s = NavigationSession(atlas, "right", registration_options={"max_iterations": 1})
    _fill(s, patient, rng)
    s.register()
    q = s.quality()
    assert not q.accepted and any("did not converge" in r for r in q.reasons)
    # a rejected registration never guides a cut or a verification touch
    for use in (s.transfer, s.atlas_to_patient, lambda: s.verify(patient.landmarks.knee_center)):
        with pytest.raises(KneenavError, match="not accepted.*did not converge"):
            use()
    # points that mostly miss the bone: the affine fit refuses them; a rigid fit that
    # trims them away (ICP keeps 30%) must not pass either
    s3 = NavigationSession(atlas, "right", registration_options={"trim_fraction": 0.3})
    _fill(s3, patient, rng)
    s3.add_points("anterior", rng.uniform(-120, 120, (3000, 3)))
    s3.register()
    assert s3.method_result.stage("affine").status == "refused"
    assert not s3.quality().accepted
    s3 = NavigationSession(atlas, "right", model="rigid",
                           registration_options={"trim_fraction": 0.3})
    _fill(s3, patient, rng)
    s3.add_points("anterior", rng.uniform(-120, 120, (3000, 3)))
    s3.register()
    q3 = s3.quality()
    assert not q3.accepted
    assert any("ICP kept only 30% of points as correspondences" in r for r in q3.reasons)
    assert any(r.startswith("only ") and "within 3.0 mm" in r for r in q3.reasons)


def _left_femur(patient):
    """The simulated right femur mirrored into a left one, in the same tracker pose."""
    surface, lm, _ = mirror(patient.surface, patient.landmarks)
    return sim.SimulatedPatient(surface, lm, patient.mesh_to_reference)


def test_session_refuses_the_other_sides_femur(atlas, patient):
    rng = np.random.default_rng(4)
    s = NavigationSession(atlas, "left")
    _fill(s, patient, rng)  # a right femur
    msg = "digitized landmarks say left but their geometry is a right femur"
    with pytest.raises(KneenavError, match=msg):
        s.patient_landmarks()
    with pytest.raises(KneenavError, match=msg):
        s.register()  # refused before any ICP, not by a misleading RMS
    assert s.registration is None
    left = _left_femur(patient)
    assert left.landmarks.side == "left"
    s2 = NavigationSession(atlas, "right")
    for n, p in sim.digitize_landmarks(left, 1.0, rng).items():
        s2.add_landmark(n, p)
    s2.add_landmark("hip_center", left.to_reference(left.landmarks.hip_center[None])[0])
    with pytest.raises(KneenavError, match="say right but their geometry is a left femur"):
        s2.patient_landmarks()


def test_left_session_mirrors_the_patient_and_refers_to_the_shipped_atlas(atlas, patient):
    """One left/right strategy (issue 8.7): the patient is mirrored, never the atlas, so
    AtlasToReference carries the *shipped* right atlas onto a left patient."""
    s = NavigationSession(atlas, "left")
    assert s.atlas is atlas and s.atlas.landmarks.side == "right"
    left = _left_femur(patient)
    _fill(s, left, np.random.default_rng(5))
    assert s.patient_landmarks().side == "left"
    s.register()
    q = s.quality()
    assert q.accepted, q.summary()
    assert s.method_result.mirrored and s.registration_info["mirrored"]
    T = s.atlas_to_patient()
    assert np.linalg.det(T[:3, :3]) < 0  # includes the mirroring
    assert tf.is_rigid(s.registration.rigid_stage.update if s.registration.rigid_stage
                       else s.registration.update)
    # the shipped atlas's lateral epicondyle lands on the left patient's lateral epicondyle
    truth = left.to_reference(left.landmarks.lateral_epicondyle[None])[0]
    est = tf.apply(T, atlas.landmarks.lateral_epicondyle[None])[0]
    assert np.linalg.norm(est - truth) < 8.0
    wrong = tf.apply(T, atlas.landmarks.medial_epicondyle[None])[0]
    assert np.linalg.norm(wrong - truth) > 40.0


def test_ap_measure_matches_the_anatomy_files_definition(atlas):
    from dataclasses import replace

    from kneenav.anatomy import files
    from kneenav.anatomy.landmarks import POINT_FIELDS
    from kneenav.method.alignment import _ap_measure

    lm = atlas.landmarks
    # make the condyles clearly unequal in AP: the lateral one 6 mm more posterior
    lm = replace(lm, lateral_posterior_condyle=lm.lateral_posterior_condyle - 6.0 * lm.ap_axis)
    y = lm.to_frame(np.array([lm.trochlear_groove, lm.medial_posterior_condyle,
                              lm.lateral_posterior_condyle]))[:, 1]
    assert _ap_measure(lm) == pytest.approx(y[0] - y[2], abs=1e-9)  # not the midpoint
    doc = {"markups": [{"coordinateSystem": "LPS", "controlPoints": [
        {"label": n, "position": getattr(lm, n).tolist()} for n in POINT_FIELDS]}]}
    assert files._from_slicer(doc).ap_depth_mm == pytest.approx(_ap_measure(lm), abs=1e-9)


def test_session_error_paths(atlas):
    s = NavigationSession(atlas, "right")
    with pytest.raises(KneenavError, match="unknown region"):
        s.add_points("tibia", np.zeros((3, 3)))
    with pytest.raises(KneenavError, match="NaN"):
        s.add_points("anterior", [[0, 0, np.nan]])
    with pytest.raises(KneenavError, match="shape"):
        s.add_points("anterior", np.zeros((3, 2)))
    with pytest.raises(KneenavError, match="unknown landmark"):
        s.add_landmark("nose", [0, 0, 0])
    with pytest.raises(KneenavError, match="one point"):
        s.add_landmark("knee_center", np.zeros((2, 3)))
    with pytest.raises(KneenavError, match="at least 30"):
        s.register()
    s.add_points("anterior", np.random.default_rng(0).normal(size=(40, 3)))
    with pytest.raises(KneenavError, match="needs the landmarks"):
        s.register()
    with pytest.raises(KneenavError, match="not registered"):
        s.verify([0, 0, 0])
    with pytest.raises(KneenavError, match="not registered"):
        s.transfer()
    with pytest.raises(KneenavError, match="no file"):
        s.save()
    with pytest.raises(KneenavError, match="side"):
        NavigationSession(atlas, "up")
    s.reset()
    assert s.n_points == 0 and not s.landmarks


def test_redigitizing_a_region_with_as_many_points_makes_the_registration_stale(atlas, patient):
    """Issue 8.6: staleness is judged by content (points and landmarks), not point count."""
    rng = np.random.default_rng(11)
    s = NavigationSession(atlas, "right")
    _fill(s, patient, rng)
    s.register()
    assert s.quality().accepted
    n = len(s.regions["anterior"])
    s.clear_region("anterior")
    again = sim.digitization_points(patient.surface, patient.landmarks, regions=("anterior",),
                                    n=n, noise_mm=0.3, rng=rng)
    s.add_points("anterior", patient.to_reference(again))
    assert len(s.regions["anterior"]) == n
    q = s.quality()
    assert not q.accepted and any("changed since the registration" in r for r in q.reasons)
    with pytest.raises(KneenavError, match="changed since the registration"):
        s.transfer()
    s.add_landmark("knee_center", s.landmarks["knee_center"] + 0.5)
    s.register()
    assert s.quality().accepted
