"""The automatic malalignment pipeline: the oracle (the patient's own intact femur as the
atlas) must reproduce the simulator's truth to 0.5 mm / 0.5 deg in every DOF."""

import numpy as np
import pytest
import trimesh
from conftest import femur_path

from kneenav import Surface
from kneenav.anatomy.detection import detect_landmarks
from kneenav.anatomy.mirror import mirror
from kneenav.atlas import Atlas
from kneenav.errors import KneenavError
from kneenav.fracture.decompose import DOF, TOLERANCES
from kneenav.fracture.malalignment import malalignment, score
from kneenav.fracture.simulate import simulate_fracture


@pytest.fixture(scope="module")
def right():
    s = Surface.load(femur_path("MC22_femur_r.ply"))
    lm = detect_landmarks(s)
    return s, lm, Atlas(s, lm, "MC22_r (oracle)")


def _check_oracle(case, result):
    sc = score(result.as_dict(), case.truth)
    for k in DOF:
        assert abs(sc["error"][k]) <= 0.5, (k, sc["error"])
    assert abs(sc["error"]["leg_length_mm"]) <= 0.5
    assert all(sc["within_tolerance"].values())
    assert not result.after_reduction.overlap
    np.testing.assert_allclose(result.scales, 1.0, atol=2e-3)
    assert result.proximal_rms_mm < 0.1 and result.distal_rms_mm < 0.1
    assert result.fits_converged and not result.rotation_ambiguous
    assert result.accepted, result.reasons


@pytest.mark.parametrize("seed, pieces, fov", [(1, 2, 305.0), (4, 3, None)])
def test_oracle_right(right, seed, pieces, fov):
    s, lm, atlas = right
    case = simulate_fracture(s, lm, np.random.default_rng(seed), comminution_pieces=pieces,
                             fov_mm=fov)
    r = malalignment(case.proximal, case.distal, list(case.comminution), "right", atlas)
    _check_oracle(case, r)
    # the whole femur in view shows the head; a 30.5 cm scan of this case cuts it off
    assert r.femoral_head_in_view == (fov is None)
    d = r.as_dict()
    assert set(DOF) <= set(d) and d["side"] == "right" and not d["mirrored"]
    for k in DOF:
        assert d["within_tolerance"][k] == (abs(d[k]) <= TOLERANCES[k])



def _study_case(femur, seed: int, config: int):
    """The fracture study's case of a synthetic femur (studies/fracture_malalignment.py:
    its ``case_rng`` and :func:`kneenav.fracture.study.simulate_configuration`)."""
    from kneenav.fracture.study import simulate_configuration

    rng = np.random.default_rng([seed, config, sum(map(ord, femur.id))])
    return simulate_configuration(femur.surface, femur.landmarks, config, rng)

def test_oracle_left_through_a_mirrored_atlas():
    s = Surface.load(femur_path("MC22_femur_l.ply"))
    lm = detect_landmarks(s)
    assert lm.side == "left"
    ms, mlm, _ = mirror(s, lm)  # the same bone as a right atlas
    case = simulate_fracture(s, lm, np.random.default_rng(7), oblique_deg=20.0)
    r = malalignment(case.proximal, case.distal, list(case.comminution), "left",
                     Atlas(ms, mlm, "MC22_l mirrored"))
    assert r.mirrored
    _check_oracle(case, r)


def test_errors(right):
    s, lm, atlas = right
    case = simulate_fracture(s, lm, np.random.default_rng(2))
    comm = list(case.comminution)
    with pytest.raises(KneenavError, match="side"):
        malalignment(case.proximal, case.distal, comm, "up", atlas)
    with pytest.raises(KneenavError, match="Atlas"):
        malalignment(case.proximal, case.distal, comm, "right", atlas=s)
    open_mesh = case.distal.copy()
    open_mesh.update_faces(np.arange(len(open_mesh.faces) - 3))
    with pytest.raises(KneenavError, match="not closed"):
        malalignment(case.proximal, open_mesh, comm, "right", atlas)
    stub = trimesh.creation.cylinder(radius=12.0, height=20.0)
    with pytest.raises(KneenavError, match="30 mm"):
        malalignment(case.proximal, stub, comm, "right", atlas)
    with pytest.raises(KneenavError, match="triangle mesh"):
        malalignment(case.proximal, np.zeros((3, 3)), comm, "right", atlas)
    with pytest.raises(KneenavError, match="missing"):
        score({"x_mm": 1.0}, case.truth)


def test_same_answer_in_another_scan_pose(right):
    """Another person's atlas (the default LHDL): the pipeline is deterministic, and with
    converged, unflagged fits the scan's pose (so the automatic start) changes the answer
    by less than the 0.1 mm / 0.1 deg repeatability target (measured here: 0.02 mm)."""
    from scipy.spatial.transform import Rotation

    s, lm, _ = right
    case = simulate_fracture(s, lm, np.random.default_rng(3), comminution_pieces=1)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [30, -50, 100], degrees=True).as_matrix()
    T[:3, 3] = [120.0, -80.0, 250.0]

    def moved(m):
        m = m.copy()
        m.apply_transform(T)
        return m

    a = malalignment(case.proximal, case.distal, list(case.comminution), "right")
    b = malalignment(moved(case.proximal), moved(case.distal),
                     [moved(c) for c in case.comminution], "right")
    assert a.fits_converged and not a.rotation_ambiguous
    for k in [*DOF, "leg_length_mm"]:
        assert abs(a.as_dict()[k] - b.as_dict()[k]) < 0.1, k
    np.testing.assert_allclose(a.input_to_frame, b.input_to_frame @ T, atol=0.1)


def test_oracle_distal_metaphysis_cut_by_the_field_of_view():
    """Regression (study case S03, configuration 1, own atlas): the distal fragment widens
    into the metaphysis but the 305 mm field of view cuts its far end, so it does not reach
    the atlas's distal end. Its starts were placed as if it did (25 and 50 mm up), none in
    the true basin (~80 mm up): a 1.3 mm RMS fit turned 147 deg about the shaft was
    accepted. The starts below the proximal cap minus the gap find it."""
    from kneenav.cohort.synthetic import base_femurs, synthetic_cohort
    from kneenav.fracture.align import far_end_cut, reaches_end

    femurs = femur_path("MC22_femur_r.ply").parent  # skips without the shared femurs
    f = {p.id: p for p in synthetic_cohort(3, 0, bases=base_femurs(femurs), prefix="S")}["S03"]
    case = _study_case(f, 0, 1)
    V = np.asarray(case.distal.vertices)
    away = np.asarray(case.proximal.vertices).mean(axis=0)
    assert reaches_end(V, away) and far_end_cut(case.distal, away)  # the case's shape
    r = malalignment(case.proximal, case.distal, list(case.comminution), f.landmarks.side,
                     Atlas(f.surface, f.landmarks, "S03 (oracle)"),
                     rng=np.random.default_rng(0))
    _check_oracle(case, r)


def test_a_piece_with_flipped_faces_is_rewound_before_its_sections_are_cut():
    # regression (review 2026-12-23): a closed piece with 20 faces flipped by an exporter
    # passed the watertight check, and its cross-section read 216 mm^2 instead of 314
    from kneenav.fracture.frame import section_area
    from kneenav.fracture.malalignment import _mesh

    cyl = trimesh.creation.cylinder(radius=10.0, height=60.0, sections=256)
    flipped = cyl.copy()
    f = flipped.faces.copy()
    side = np.flatnonzero(np.abs(flipped.face_normals[:, 2]) < 0.5)[:20]
    f[side] = f[side][:, ::-1]
    flipped = trimesh.Trimesh(flipped.vertices, f, process=False)
    assert flipped.is_watertight and not flipped.is_winding_consistent
    fixed = _mesh(flipped, "distal fragment")
    assert fixed.is_winding_consistent and fixed.volume > 0
    area = section_area(fixed, [0, 0, 5.0], [0, 0, 1])
    assert abs(area - cyl.volume / 60.0) < 0.1, area
    inside_out = trimesh.Trimesh(cyl.vertices, cyl.faces[:, ::-1], process=False)
    assert _mesh(inside_out, "distal fragment").volume > 0
    assert _mesh(cyl, "distal fragment") is cyl  # a sound piece is not copied


def test_the_wrong_side_is_rejected_not_measured():
    # regression (review 2026-12-23): MC22 right measured as a left femur was accepted,
    # x 49 mm and rotation -87 deg against the truth's 26 mm and -39 deg
    s = Surface.load(femur_path("MC22_femur_r.ply"))
    lm = detect_landmarks(s)
    case = simulate_fracture(s, lm, np.random.default_rng(3), gap_mm=30.0,
                             comminution_pieces=1)
    r = malalignment(case.proximal, case.distal, list(case.comminution), "left")
    assert not r.accepted and set(r.unreliable) == {*DOF, "leg_length_mm"}
    assert any("--side" in why for why in r.reasons), r.reasons
    assert all(v is None for v in r.within_tolerance.values())


def test_a_piece_of_shaft_on_another_persons_atlas_leaves_its_rotation_unmeasured():
    # regression (fracture study, seed 0, S02 configuration 1, the LHDL atlas): the proximal
    # fragment, a piece of shaft, fitted the atlas at 1.26 mm RMS and was accepted with its
    # rotation 16.6 deg off and x / y off by 11.3 / 11.0 mm
    from kneenav.atlas import load_default_atlas
    from kneenav.cohort.synthetic import base_femurs, synthetic_cohort
    from kneenav.fracture.malalignment_result import MAX_SHAFT_RMS_MM, ROTATION_DEPENDENT

    femur_path("MC22_femur_l.ply")
    s02 = synthetic_cohort(2, 0, bases=base_femurs(), prefix="S")[1]
    assert s02.id == "S02" and s02.base == "MC22_femur_l"
    case = _study_case(s02, 0, 1)
    r = malalignment(case.proximal, case.distal, list(case.comminution),
                     s02.landmarks.side, load_default_atlas())
    assert not r.femoral_head_in_view and r.proximal_rms_mm > MAX_SHAFT_RMS_MM
    assert set(ROTATION_DEPENDENT) <= set(r.unreliable) and not r.accepted
    assert any("piece of shaft" in why for why in r.reasons)
    assert all(r.within_tolerance[k] is None for k in ROTATION_DEPENDENT)
    # its whole-surface refit, no longer held by the sampled fits' crop, slides along the
    # shaft to the edge of the atlas region: its place along the shaft is not determined
    # either, so nothing is measured (before 2026-12-24 the crop's edge held it, and leg
    # length and z were reported, 4.2 / 4.7 mm off)
    assert "slid to the edge" in (r.timings.get("refine_failed") or "")
    assert set(r.unreliable) == {*DOF, "leg_length_mm"} and not r.fits_converged
    assert all(v is None for v in r.within_tolerance.values())


def test_the_refit_of_a_piece_of_shaft_does_not_depend_on_the_samples():
    # regression (fracture study, hold-out seed 2, S01 configuration 1, the LHDL atlas): the
    # refit was cropped 10 mm around the screening pose, whose edge held it, so two sample
    # draws gave answers 0.18 mm / 0.18 deg apart (0.430 / 0.418 mm RMS); around the sampled
    # fit with a 30 mm margin both reach the same minimum (0.391 mm)
    from kneenav.atlas import load_default_atlas
    from kneenav.cohort.synthetic import base_femurs, synthetic_cohort

    femur_path("LHDL_CT_femur_r.ply")
    s01 = synthetic_cohort(1, 2, bases=base_femurs(), prefix="S")[0]
    assert s01.id == "S01" and s01.base == "LHDL_CT_femur_r"
    case = _study_case(s01, 2, 1)
    a, b = (malalignment(case.proximal, case.distal, list(case.comminution),
                         s01.landmarks.side, load_default_atlas(),
                         rng=np.random.default_rng(seed)) for seed in (0, 1))
    assert not a.femoral_head_in_view and a.accepted and b.accepted
    assert abs(a.proximal_rms_mm - b.proximal_rms_mm) < 1e-4
    for k in DOF:
        assert abs(getattr(a.malalignment, k) - getattr(b.malalignment, k)) < 0.01, k
    assert abs(a.leg_length_mm - b.leg_length_mm) < 0.01


def test_oracle_distal_piece_of_shaft_is_judged_on_full_fits():
    # regression (fracture study, seed 1, S04 configuration 2, its own femur as the atlas):
    # exact to 1e-14 mm RMS, yet rejected as ambiguous: a distal piece of shaft's screening
    # fits (0.37 mm and 4.5 % more, turned 10.7 deg apart) stop early; fitted fully, the
    # rival does not hold
    from kneenav.cohort.synthetic import base_femurs, synthetic_cohort

    femur_path("LHDL_CT_femur_r.ply")
    s04 = synthetic_cohort(4, 1, bases=base_femurs(), prefix="S")[3]
    assert s04.id == "S04" and s04.base == "LHDL_CT_femur_r"
    case = _study_case(s04, 1, 2)
    r = malalignment(case.proximal, case.distal, list(case.comminution),
                     s04.landmarks.side, Atlas(s04.surface, s04.landmarks, "S04 (oracle)"))
    _check_oracle(case, r)


def test_a_rival_that_still_fits_turned_apart_keeps_the_distal_piece_ambiguous():
    # a cylinder fits equally well turned about its axis: the rival's full fit holds, so the
    # ambiguity stands; a rival whose fit cannot run is no rival
    from types import SimpleNamespace

    from kneenav.fracture.malalignment import _rival_holds
    from kneenav.registration import icp
    from kneenav.registration.damped import DAMPED_RIGID

    cyl = trimesh.creation.cylinder(radius=12.0, height=80.0, sections=96)
    surface = Surface.from_mesh(cyl, check_units=False)
    rng = np.random.default_rng(3)
    lateral = np.abs(cyl.face_normals[:, 2]) < 0.5
    P = surface.sample(300, rng, lateral) + rng.normal(scale=0.05, size=(300, 3))
    chosen = icp(P, surface, init=np.eye(4), model=DAMPED_RIGID, tolerance=1e-9)
    a = np.radians(11 * 360.0 / 96)  # the 96-gon onto itself, 41.25 deg about its axis
    turned = np.eye(4)
    turned[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    rival = SimpleNamespace(transform=turned, rms=chosen.rms)
    assert _rival_holds([rival], chosen, P, surface, 1e-9)
    broken = SimpleNamespace(transform=np.full((4, 4), np.nan), rms=chosen.rms)
    assert not _rival_holds([broken], chosen, P, surface, 1e-9)
    assert not _rival_holds([], chosen, P, surface, 1e-9)


def test_an_atlas_too_small_for_the_fragment_says_so_and_another_atlas_measures_it():
    # regression (fracture study, hold-out seed 3, S01 configuration 2, the MC22_r atlas): a
    # piece of shaft of a long, thick femur (derived from LHDL's, 498 mm) needs MC22 scaled
    # by 1 / 0.798; the error said only that the atlas could not be scaled
    from kneenav.atlas import load_atlas, load_default_atlas
    from kneenav.cohort.synthetic import base_femurs, synthetic_cohort
    from kneenav.fracture.atlas_choice import choose_atlas

    mc22 = load_atlas(femur_path("MC22_femur_r.ply"), side="right")
    femur_path("LHDL_CT_femur_r.ply")
    s01 = synthetic_cohort(1, 3, bases=base_femurs(), prefix="S")[0]
    assert s01.id == "S01" and s01.base == "LHDL_CT_femur_r"
    case = _study_case(s01, 3, 2)
    args = (case.proximal, case.distal, list(case.comminution), "right")
    with pytest.raises(KneenavError, match=r"within \(0.8, 1.25\) \(its fit needed 0\.79"
                                           r".*give another atlas"):
        malalignment(*args, mc22)
    r, trials = choose_atlas(lambda atlas: malalignment(*args, atlas),
                             [mc22, load_default_atlas()])
    assert "its fit needed" in trials[0].error and trials[1].error is None
    assert r.atlas == trials[1].atlas
