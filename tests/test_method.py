"""The method layer: start pose -> rigid -> basin check -> affine -> verdict (issue 8)."""

from __future__ import annotations

import os
from dataclasses import FrozenInstanceError, replace

import numpy as np
import pytest

from kneenav import KneenavError
from kneenav import transforms as tf
from kneenav.anatomy import detect_landmarks
from kneenav.anatomy.mirror import mirror
from kneenav.anatomy.regions import digitization_points
from kneenav.atlas import DEMO_PATIENT_MESH, data_path, load_default_atlas
from kneenav.method import (
    BasinSearch,
    QualityPolicy,
    check_basin,
    initial_alignment,
    run_method,
)
from kneenav.registration import register, rigid_icp
from kneenav.surface import Surface


@pytest.fixture(scope="module")
def atlas():
    return load_default_atlas()


@pytest.fixture(scope="module")
def patient():
    s = Surface.load(data_path(DEMO_PATIENT_MESH), name="MC22_femur_r")
    return s, detect_landmarks(s, side="right")


@pytest.fixture(scope="module")
def digitized(patient):
    s, lm = patient
    P, labels = digitization_points(s, lm, n=600, noise_mm=0.3, rng=np.random.default_rng(3),
                                    return_labels=True)
    return P, labels


def _rotation_deg(T_a, T_b) -> float:
    """Rotation angle between two rigid poses (deg)."""
    return tf.rotation_angle_deg(T_a @ tf.invert(T_b))


def test_method_from_landmarks_is_accepted_and_reports_every_stage(atlas, patient, digitized):
    s, lm = patient
    P, labels = digitized
    m = run_method(P, atlas, landmarks=lm, labels=labels)
    assert m.accepted, m.verdict.summary()
    assert [st.name for st in m.stages] == ["rigid", "affine"]
    assert all(st.status == "done" for st in m.stages)
    assert m.start_source == "landmarks" and not m.mirrored
    assert m.registration is m.stages[-1].result and m.registration.model == "affine"
    assert tf.is_rigid(m.rigid.update)
    np.testing.assert_allclose(m.atlas_to_patient @ m.patient_to_atlas, np.eye(4), atol=1e-9)
    d = m.to_dict()
    assert d["verdict"]["status"] == "accepted" and len(d["stages"]) == 2
    assert d["basin"]["restarts"] == ["x+35", "x-35"]


def test_basin_check_recovers_the_transepicondylar_false_minimum(atlas, patient, digitized):
    """Issue 8.3: the false basin (~34 deg about the transepicondylar axis, RMS ~4 mm) used to
    be returned converged=True. From a start in it, bare ICP stays there; the method leaves."""
    s, lm = patient
    P, labels = digitized
    init = initial_alignment(lm, atlas.landmarks)
    good = rigid_icp(P, atlas.surface, init)
    F = atlas.landmarks.frame()
    turn = tf.rotation_about_axis(F[:3, 0], 34.0, atlas.landmarks.knee_center)
    false_start = turn @ good.transform
    trapped = register(P, atlas.surface, false_start, model="rigid")
    assert trapped.converged and trapped.rms > 2 * good.rms  # the bug: converged, wrong
    assert _rotation_deg(trapped.transform, good.transform) > 20
    m = run_method(P, atlas, init=false_start, labels=labels)
    assert m.basin.switched and m.basin.best == "x-35"
    assert _rotation_deg(m.rigid.transform, good.transform) < 0.1
    assert abs(m.rigid.rms - good.rms) < 0.01 and tf.is_rigid(m.rigid.update)
    assert m.accepted, m.verdict.summary()
    # with the check off the method keeps the false minimum, and the verdict rejects it
    off = run_method(P, atlas, init=false_start, labels=labels, basin=None)
    assert off.basin is None and not off.accepted
    assert any("RMS" in r for r in off.verdict.reasons)


def test_overlap_gives_the_same_result(atlas, patient, digitized):
    """Issue 12: the basin check beside the affine stage (navigation) changes nothing, when
    it keeps the rigid minimum and when it switches (the affine stage is then redone)."""
    s, lm = patient
    P, labels = digitized
    good = rigid_icp(P, atlas.surface, initial_alignment(lm, atlas.landmarks))
    turn = tf.rotation_about_axis(atlas.landmarks.frame()[:3, 0], 34.0,
                                  atlas.landmarks.knee_center)
    for start in (dict(landmarks=lm), dict(init=turn @ good.transform)):
        a = run_method(P, atlas, labels=labels, **start)
        b = run_method(P, atlas, labels=labels, overlap=True, **start)
        assert b.basin.switched == a.basin.switched and b.accepted == a.accepted
        np.testing.assert_array_equal(b.patient_to_atlas, a.patient_to_atlas)
        assert b.verdict.to_dict() == a.verdict.to_dict()
    assert b.basin.switched  # the second start is in the false basin


def test_rigid_stage_coarse_then_all_points_reaches_the_same_minimum(atlas, patient,
                                                                     digitized):
    """Issue 12: a coarse-to-fine rigid stage (250 points, then all 600 with the same
    stopping rule) reaches the same minimum as rigid ICP on all points; off by default."""
    from kneenav.method.pipeline import rigid_stage

    s, lm = patient
    P, _ = digitized
    init = initial_alignment(lm, atlas.landmarks)
    direct = rigid_icp(P, atlas.surface, init)
    staged = rigid_stage(P, atlas.surface, init, coarse_points=250)
    assert np.array_equal(rigid_stage(P, atlas.surface, init).transform, direct.transform)
    tight = rigid_icp(P, atlas.surface, init, tolerance=1e-10)  # the minimum itself
    # both stop on the flat bottom of the RMS valley, a few hundredths of a degree from the
    # minimum (here 0.019 deg direct, 0.040 staged)
    assert _rotation_deg(staged.transform, tight.transform) < 0.06
    assert _rotation_deg(direct.transform, tight.transform) < 0.06
    assert abs(staged.rms - direct.rms) < 1e-4 and staged.converged
    assert np.array_equal(staged.init, init) and tf.is_rigid(staged.update)
    assert staged.n_points == len(P)
    # too few points for a coarse pass, or outlier rejection: rigid ICP as it is
    few = P[:400]
    assert np.array_equal(rigid_stage(few, atlas.surface, init, coarse_points=250).transform,
                          rigid_icp(few, atlas.surface, init).transform)
    trim = rigid_stage(P, atlas.surface, init, coarse_points=250, trim_fraction=0.9)
    assert np.array_equal(trim.transform,
                          rigid_icp(P, atlas.surface, init, trim_fraction=0.9).transform)


def test_basin_check_keeps_a_good_minimum(atlas, patient, digitized):
    s, lm = patient
    P, _ = digitized
    good = rigid_icp(P, atlas.surface, initial_alignment(lm, atlas.landmarks))
    same, report = check_basin(P, atlas.surface, good, atlas.landmarks)
    assert same is good and not report.switched and report.best == "primary"
    assert len(report.restart_rms_mm) == 2
    with pytest.raises(KneenavError, match="axes must be among"):
        BasinSearch(axes=("w",))


def test_a_start_less_registration_is_rejected(atlas, patient, digitized):
    """Issue 8.4: init=None means identity; the result runs but is never accepted."""
    P, labels = digitized
    m = run_method(P, atlas, labels=labels)
    assert m.start_source == "none" and not m.accepted
    assert any("no start pose" in r for r in m.verdict.reasons)
    # a rejected registration hands out no transform that carries the plan (review 3)
    with pytest.raises(KneenavError, match="rejected.*no start pose"):
        _ = m.atlas_to_patient
    assert m.patient_to_atlas.shape == (4, 4)  # kept for review


def test_a_refused_affine_stage_keeps_its_rigid_stage(atlas, patient):
    s, lm = patient
    P = digitization_points(s, lm, regions=("anterior",), n=200, rng=np.random.default_rng(1))
    m = run_method(P, atlas, landmarks=lm)
    assert m.stage("affine").status == "refused" and "degenerated" in m.stage("affine").reason
    assert m.stage("rigid").status == "done" and m.registration is m.rigid
    assert not m.accepted and any("affine stage refused" in r for r in m.verdict.reasons)
    assert m.refused is m.stage("affine")


def test_left_patient_is_mirrored_onto_the_shipped_atlas(atlas, patient):
    """Issue 8.7: one left/right strategy: the patient is mirrored, transforms refer to the
    atlas as shipped."""
    s, lm = patient
    ls, llm, _ = mirror(s, lm)
    P = digitization_points(ls, llm, n=600, noise_mm=0.3, rng=np.random.default_rng(4))
    m = run_method(P, atlas, landmarks=llm)
    assert m.mirrored and m.accepted, m.verdict.summary()
    assert np.linalg.det(m.patient_to_atlas[:3, :3]) < 0 and tf.is_rigid(m.rigid.update)
    est = tf.apply(m.atlas_to_patient, atlas.landmarks.lateral_epicondyle[None])[0]
    assert np.linalg.norm(est - llm.lateral_epicondyle) < 8.0


def test_wrong_side_landmarks_are_refused(atlas, patient):
    """Issue 8.5: a landmark file saying right on a left femur skipped the mirroring."""
    s, lm = patient
    _, llm, _ = mirror(s, lm)
    with pytest.raises(KneenavError, match="side='right' but their geometry is a left femur"):
        initial_alignment(replace(llm, side="right"), atlas.landmarks)
    with pytest.raises(KneenavError, match="different units"):
        initial_alignment(replace(lm, ml_width_mm=lm.ml_width_mm / 10), atlas.landmarks)


def test_units_collapse_and_degenerate_subsets_are_refused(atlas, patient, digitized):
    """Issue 8.5: cm/inches, a start that scales by 1e-3, a collinear trimmed subset and a
    1.7 mm patch were all accepted with tiny RMS values."""
    s, lm = patient
    P, _ = digitized
    init = initial_alignment(lm, atlas.landmarks)
    for factor in (0.1, 1 / 25.4):  # cm, inches
        with pytest.raises(KneenavError, match="cm or inches"):
            register(P * factor, atlas.surface, model="rigid")
        with pytest.raises(KneenavError, match="cm or inches"):
            run_method(P * factor, atlas, init=init)
    S = np.diag([1e-3, 1e-3, 1e-3, 1.0])
    with pytest.raises(KneenavError, match="start pose scales the points"):
        register(P, atlas.surface, S @ init, model="rigid")
    # 30 collinear points near the surface and 70 far off: trimming to 30% keeps the line
    c = atlas.surface.closest(atlas.landmarks.trochlear_groove[None])
    u = np.cross(c.normals[0], [0.0, 0.0, 1.0])
    u /= np.linalg.norm(u)
    line = c.points[0] + np.linspace(-15, 15, 30)[:, None] * u
    far = c.points[0] + 80.0 + np.random.default_rng(0).normal(size=(70, 3)) * 20.0
    with pytest.raises(KneenavError, match="kept by trim_fraction.*collinear"):
        register(np.vstack([line, far]), atlas.surface, model="rigid", trim_fraction=0.3)
    patch = c.points[0] + np.random.default_rng(1).uniform(-0.85, 0.85, (5, 3))
    with pytest.raises(KneenavError, match="span only"):
        register(patch, atlas.surface, model="affine")


def test_policy_is_frozen_and_judges_by_its_thresholds(atlas, patient, digitized):
    s, lm = patient
    P, labels = digitized
    with pytest.raises(FrozenInstanceError):
        QualityPolicy().max_rms_mm = 5.0
    strict = QualityPolicy(max_rms_mm=0.1)
    m = run_method(P, atlas, landmarks=lm, labels=labels, policy=strict)
    assert not m.accepted and any("RMS" in r and "> 0.1 mm" in r for r in m.verdict.reasons)
    assert m.to_dict()["policy"]["max_rms_mm"] == 0.1
    thin = labels != "posterior_medial_condyle"
    m2 = run_method(P[thin], atlas, landmarks=lm, labels=labels[thin])
    assert not m2.accepted and m2.verdict.missing_regions == ("posterior_medial_condyle",)


def test_method_error_paths(atlas, patient, digitized):
    s, lm = patient
    P, labels = digitized
    with pytest.raises(KneenavError, match="not both"):
        run_method(P, atlas, landmarks=lm, init=np.eye(4))
    with pytest.raises(KneenavError, match="region labels"):
        run_method(P, atlas, landmarks=lm, labels=labels[:10])
    with pytest.raises(KneenavError, match="start_source"):
        run_method(P, atlas, init=np.eye(4), start_source="guess")
    with pytest.raises(KneenavError, match="Atlas"):
        run_method(P, atlas.surface.vertices)
    with pytest.raises(KneenavError, match="model must be"):
        run_method(P, atlas, landmarks=lm, model="banana")


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork (POSIX)")
def test_overlap_threads_survive_a_fork():
    """Regression: a process forked after run_method(overlap=True) had made its thread pools
    (a study's worker, the navigation crash test's child) waited forever on a basin check
    submitted to a thread that did not exist in the child."""
    from kneenav.method import pipeline

    assert pipeline._pool("basin").submit(int, 7).result(timeout=5) == 7  # parent's pool
    pid = os.fork()
    if pid == 0:  # pragma: no cover - child
        try:
            ok = pipeline._pool("basin").submit(int, 8).result(timeout=5) == 8
        except Exception:
            ok = False
        os._exit(0 if ok else 1)
    _, status = os.waitpid(pid, 0)
    assert os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0


def test_unlabelled_single_region_digitization_is_rejected_by_default(atlas, patient):
    """Regression (review 3): points of one region with no labels were accepted with the
    knee 12 mm off; the default infers each point's region, so the layout check runs."""
    s, lm = patient
    P = digitization_points(s, lm, regions=["lateral"], n=300, noise_mm=0.3,
                            rng=np.random.default_rng(0))
    m = run_method(P, atlas, landmarks=lm)
    assert not m.accepted
    assert any("region" in r for r in m.verdict.reasons), m.verdict.reasons
    # the full protocol without labels is still accepted
    P_all, _ = digitization_points(s, lm, n=600, noise_mm=0.3, rng=np.random.default_rng(3),
                                   return_labels=True)
    assert run_method(P_all, atlas, landmarks=lm).accepted


@pytest.mark.parametrize("kwargs, match", [
    (dict(max_rms_mm=float("nan")), "max_rms_mm"),
    (dict(max_rms_mm="1.5"), "max_rms_mm"),
    (dict(min_inlier_fraction=float("nan")), "min_inlier_fraction"),
    (dict(min_inlier_fraction=1.5), "min_inlier_fraction"),
    (dict(min_points=-1), "min_points"),
    (dict(scale_range=(float("nan"), float("nan"))), "scale_range"),
    (dict(scale_range=(1.1, 1.2)), "scale_range"),
    (dict(require_start="yes"), "require_start"),
    (dict(required_regions="anterior"), "required_regions"),
])
def test_policy_refuses_values_that_would_switch_a_check_off(kwargs, match):
    with pytest.raises(KneenavError, match=match):
        QualityPolicy(**kwargs)


def test_wrong_kinds_of_arguments_are_one_clear_error(atlas, patient, digitized):
    s, lm = patient
    P, _ = digitized
    with pytest.raises(KneenavError, match="policy must be"):
        run_method(P, atlas, landmarks=lm, policy={"max_rms_mm": 1.5})
    with pytest.raises(KneenavError, match="basin must be"):
        run_method(P, atlas, landmarks=lm, basin="off")
    with pytest.raises(KneenavError, match="unknown option.*max_iter\\b"):
        run_method(P, atlas, landmarks=lm, max_iter=5)
    with pytest.raises(KneenavError, match="landmarks must be"):
        run_method(P, atlas, landmarks=lm.knee_center)
    with pytest.raises(KneenavError, match="pass its .landmarks"):
        initial_alignment(lm, atlas)
    with pytest.raises(KneenavError, match="BasinSearch n_points"):
        BasinSearch(n_points=0)
    m = run_method(P, atlas, landmarks=lm)
    with pytest.raises(KneenavError):
        m.registration.apply(P[:, :2])
    with pytest.raises(KneenavError):
        m.registration.apply([[np.nan, 0, 0]])
    assert m.registration.apply(P[0]).shape == (3,)
