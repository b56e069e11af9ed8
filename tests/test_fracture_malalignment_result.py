"""The malalignment verdict: the DOFs a measurement cannot vouch for, from its own signals."""

import pytest

from kneenav.cli.fracture import _table
from kneenav.fracture.collision import Contact
from kneenav.fracture.decompose import DOF
from kneenav.fracture.malalignment_result import (
    KEYS,
    MAX_FIT_RMS_MM,
    MAX_OVERLAP_MM,
    MAX_ROTATION_DEG,
    MAX_SHAFT_RMS_MM,
    ROTATION_DEPENDENT,
    score,
    verdict,
)

APART = Contact(False, 0.0, 1.5)


def test_a_clean_measurement_is_accepted():
    assert verdict(False, True, APART) == ((), ())
    # touching within the rough faces' noise is no rejection
    assert verdict(False, True, Contact(True, MAX_OVERLAP_MM - 0.1, 0.0)) == ((), ())


def test_an_ambiguous_periaxial_angle_takes_the_frame_dependent_dofs():
    bad, why = verdict(True, True, APART)
    assert bad == ROTATION_DEPENDENT and len(why) == 1 and "ambiguous" in why[0]
    # leg length and the shift along the shaft do not depend on the periaxial angle
    assert "z_mm" not in bad and "leg_length_mm" not in bad


def test_a_fragment_turned_about_the_shaft_is_implausible():
    # regression (label study, MC22 left configuration 2 with the LHDL atlas: rotation off
    # by 204 deg, varus/valgus by 16 deg, and not flagged ambiguous)
    bad, why = verdict(False, True, APART, -150.0)
    assert bad == ROTATION_DEPENDENT and "-150 deg is implausible" in why[0]
    assert verdict(False, True, APART, MAX_ROTATION_DEG - 1.0) == ((), ())
    # both signals: one reason each, the DOFs once
    bad, why = verdict(True, True, APART, 150.0)
    assert bad == ROTATION_DEPENDENT and len(why) == 2


def test_a_piece_of_shaft_that_fits_the_atlas_loosely_has_no_periaxial_angle():
    # regression (study seeds 0 and 1: proximal pieces of shaft fitted at 1.08-1.37 mm RMS
    # were accepted with rotations 14.5-135 deg off and x/y off by up to 24 mm; seeds 0 and
    # 3: with their angle rejected, the leg lengths kept were up to 8.6 / 11.9 mm off)
    bad, why = verdict(False, True, APART, 10.0, (1.26, 1.5), None, 1.26)
    assert bad == KEYS and len(why) == 1
    assert "piece of shaft" in why[0] and "1.26 mm RMS" in why[0] and "--atlas" in why[0]
    assert "leg length" in why[0]
    # a close fit (own, contralateral) keeps every DOF; with the head in view: not asked
    assert verdict(False, True, APART, 10.0, (0.7, 1.5), None, MAX_SHAFT_RMS_MM) == ((), ())
    assert verdict(False, True, APART, 10.0, (2.0, 1.5), None, None) == ((), ())
    assert verdict(False, True, APART, 10.0, (1.0, 1.5), None, float("nan"))[0] == KEYS
    # with the ambiguity flag as well: both reasons, the DOFs once
    bad, why = verdict(True, True, APART, 10.0, (1.26, 1.5), None, 1.26)
    assert bad == KEYS and len(why) == 2
    # the ambiguity flag alone (a close fit turned apart) keeps z and leg length
    bad, why = verdict(True, True, APART, 10.0, (0.6, 1.5), None, 0.6)
    assert bad == ROTATION_DEPENDENT and len(why) == 1


@pytest.mark.parametrize("converged, contact, word", [
    (False, APART, "iteration cap"),
    (True, Contact(True, MAX_OVERLAP_MM + 0.5, 0.0), "interpenetrate by 2.5 mm")])
def test_a_creeping_fit_or_interpenetrating_fragments_take_every_dof(converged, contact, word):
    bad, why = verdict(True, converged, contact)
    assert bad == KEYS and len(why) == 2 and word in " ".join(why)


def test_a_fragment_that_does_not_fit_the_atlas_takes_every_dof():
    # regression (review 2026-12-23): a right femur measured with --side left fitted the
    # atlas at 3.52 / 2.85 mm RMS and was accepted with 49 mm and 87 deg of error
    bad, why = verdict(False, True, APART, -86.9, (3.52, 2.85))
    assert bad == KEYS and len(why) == 1 and "3.52 mm RMS" in why[0] and "--side" in why[0]
    assert verdict(False, True, APART, 10.0, (MAX_FIT_RMS_MM - 0.5, 2.45)) == ((), ())
    assert verdict(False, True, APART, 10.0, (1.0, float("nan")))[0] == KEYS
    # a rotation that is not a number is no pass
    bad, why = verdict(False, True, APART, float("nan"), (1.0, 1.0))
    assert bad == ROTATION_DEPENDENT and "not a number" in why[0]


def test_the_table_prints_no_value_for_an_unreliable_dof(capsys):
    values = {k: 1.25 for k in KEYS} | {"unreliable": list(ROTATION_DEPENDENT)}
    within = {k: (None if k in ROTATION_DEPENDENT else True) for k in DOF}
    _table(values, None, within)
    rows = {line.split("  ")[1].strip(): line for line in capsys.readouterr().out.splitlines()[1:]}
    assert sum("unreliable" in r for r in rows.values()) == len(ROTATION_DEPENDENT)
    assert sum("1.25" in r for r in rows.values()) == len(KEYS) - len(ROTATION_DEPENDENT)
    # with a truth: no error printed for an unreliable DOF either
    _table(values, {k: 1.0 for k in KEYS}, within)
    rows = capsys.readouterr().out.splitlines()[1:]
    assert sum(r.rstrip().endswith("0.25") for r in rows) == len(KEYS) - len(ROTATION_DEPENDENT)


def test_score_names_what_is_missing():
    from kneenav.errors import KneenavError

    with pytest.raises(KneenavError, match="leg_length_mm"):
        score({k: 0.0 for k in DOF}, {k: 0.0 for k in KEYS})


def test_an_angle_error_is_the_shortest_turn():
    """Regression: -175 deg against 170 deg was scored 345 deg off (the study printed
    rotation errors of 201-227 deg); it is 15 deg. Millimetres are not wrapped."""
    truth = {k: 0.0 for k in KEYS} | {"rotation_deg": 170.0, "x_mm": 200.0}
    est = {k: 0.0 for k in KEYS} | {"rotation_deg": -175.0, "x_mm": -200.0,
                                    "varus_valgus_deg": 359.0}
    err = score(est, truth)["error"]
    assert err["rotation_deg"] == pytest.approx(15.0)
    assert err["varus_valgus_deg"] == pytest.approx(-1.0)
    assert err["x_mm"] == pytest.approx(-400.0)
    assert score(est, truth)["within_tolerance"]["rotation_deg"]


def test_a_failed_refit_names_itself_not_the_iteration_cap():
    bad, why = verdict(False, False, APART, 0.0, (1.0, 1.0), refit_failure="degenerate")
    assert set(bad) == set(KEYS)
    assert any("refit on the whole bone surface failed (degenerate)" in w for w in why)
    assert not any("iteration cap" in w for w in why)
