"""The side given checked against the femoral head or condyles in view: fitted as given
and mirrored, a mirror image that fits clearly better rejects every DOF with 'check
--side'; the right side is not flagged."""

import numpy as np
import pytest
from conftest import femur_path

from kneenav.fracture.collision import Contact
from kneenav.fracture.handedness import OTHER_SIDE_RATIO, SideCheck, other_side_rms
from kneenav.fracture.malalignment import malalignment, score
from kneenav.fracture.malalignment_result import KEYS, verdict
from kneenav.fracture.simulate import simulate_fracture

APART = Contact(False, 0.0, 5.0)


@pytest.mark.parametrize("end", ["femoral head", "condyles"])
def test_a_mirror_image_that_fits_clearly_better_calls_the_side_wrong(end):
    r = OTHER_SIDE_RATIO[end]
    assert SideCheck("left", end, 2.0, 2.0 * r - 0.01).other_side
    assert not SideCheck("left", end, 2.0, 2.0 * r + 0.01).other_side
    assert not SideCheck("left", end, 1.0, 1.3).other_side  # the side given fits better
    assert not SideCheck("left", end, 1.0, float("nan")).other_side  # no mirrored fit
    why = SideCheck("left", end, 2.0, 0.5).reason()
    assert "a right femur, not a left one" in why and "check --side" in why and end in why
    d = SideCheck("right", end, 2.0, 0.5).to_dict()
    assert d == {"side": "right", "end": end, "given_rms_mm": 2.0, "mirrored_rms_mm": 0.5,
                 "other_side": True}


def test_the_verdict_rejects_every_dof_when_the_side_is_wrong():
    bad, why = verdict(False, True, APART, 10.0, (1.0, 1.0), None, None,
                       SideCheck("right", "condyles", 1.5, 0.9))
    assert set(bad) == set(KEYS) and len(why) == 1 and "check --side" in why[0]
    assert verdict(False, True, APART, 10.0, (1.0, 1.0), None, None,
                   SideCheck("right", "condyles", 0.9, 1.5)) == ((), ())
    assert verdict(False, True, APART, 10.0, (1.0, 1.0), None, None, None) == ((), ())


def test_the_same_search_runs_on_the_mirror_image_and_a_failed_one_has_no_rms():
    from types import SimpleNamespace

    from kneenav.errors import KneenavError

    P = np.random.default_rng(0).normal(size=(300, 3)) * [5.0, 5.0, 60.0] + [30.0, 2.0, 0.0]
    seen = {}

    def search(points, away):
        seen["points"], seen["away"] = points, away
        return [(SimpleNamespace(rms=0.7), None)]

    assert other_side_rms(search, P, [40.0, 1.0, -100.0]) == 0.7
    np.testing.assert_allclose(seen["points"], P * [-1.0, 1.0, 1.0])
    np.testing.assert_allclose(seen["away"], [-40.0, 1.0, -100.0])

    def fails(points, away):
        raise KneenavError("every automatic start failed to register the fragment")

    assert np.isnan(other_side_rms(fails, P, [0.0, 0.0, -100.0]))


@pytest.fixture(scope="module")
def embedded_case():
    """A fracture of the embedded atlas's own right femur, the whole bone in view."""
    from kneenav.atlas import load_default_atlas

    atlas = load_default_atlas()
    case = simulate_fracture(atlas.surface, atlas.landmarks, np.random.default_rng(5),
                             gap_mm=30.0, comminution_pieces=1)
    return atlas, case


def test_the_side_given_is_confirmed_by_the_femoral_head(embedded_case):
    atlas, case = embedded_case
    r = malalignment(case.proximal, case.distal, list(case.comminution), "right", atlas)
    assert r.femoral_head_in_view and r.accepted, r.reasons
    sc = r.side_check
    assert sc.end == "femoral head" and not sc.other_side
    assert sc.given_rms_mm < 0.1 < sc.mirrored_rms_mm  # the oracle: its own shape
    assert r.as_dict()["side_check"] == sc.to_dict()


def test_the_other_side_declared_is_rejected_saying_so(embedded_case):
    atlas, case = embedded_case
    r = malalignment(case.proximal, case.distal, list(case.comminution), "left", atlas)
    assert r.side_check.other_side and not r.accepted
    assert set(r.unreliable) == set(KEYS)
    assert any("looks like a right femur, not a left one; check --side" in w
               for w in r.reasons), r.reasons
    assert all(v is None for v in r.within_tolerance.values())


def test_a_wrong_side_the_other_checks_passed_is_rejected():
    # regression (fracture study seed 0, S02 configuration 2, the MC22 right atlas; the
    # patient a left femur declared right): accepted with x 67.6 mm and varus/valgus 11.3
    # deg off; every fit check passed (proximal piece of shaft 0.71 mm RMS, distal 2.56)
    from kneenav.atlas import load_atlas
    from kneenav.cohort.synthetic import base_femurs, synthetic_cohort
    from kneenav.fracture.study import simulate_configuration

    atlas = load_atlas(femur_path("MC22_femur_r.ply"), side="right")
    s02 = synthetic_cohort(2, 0, bases=base_femurs(), prefix="S")[1]
    assert s02.id == "S02" and s02.landmarks.side == "left"
    rng = np.random.default_rng([0, 2, sum(map(ord, s02.id))])  # the study's case_rng
    case = simulate_configuration(s02.surface, s02.landmarks, 2, rng)
    wrong = malalignment(case.proximal, case.distal, list(case.comminution), "right", atlas)
    assert not wrong.femoral_head_in_view and wrong.side_check.end == "condyles"
    assert wrong.side_check.other_side and not wrong.accepted
    err = score(wrong.as_dict(), case.truth)["error"]
    assert abs(err["x_mm"]) > 10.0  # what would have been reported
    right = malalignment(case.proximal, case.distal, list(case.comminution), "left", atlas)
    assert not right.side_check.other_side and right.accepted, right.reasons
