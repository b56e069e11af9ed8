"""Accepted measurements with several atlases that disagree (kneenav.fracture.atlas_agreement)."""

from kneenav.fracture.atlas_agreement import disagreement, with_agreement
from kneenav.fracture.collision import Contact
from kneenav.fracture.decompose import DOF, TOLERANCES, Malalignment
from kneenav.fracture.malalignment_result import KEYS, ROTATION_DEPENDENT


def _values(**kw):
    return {k: 0.0 for k in KEYS} | kw


def test_measurements_within_their_tolerances_of_each_other_agree():
    near = {k: 0.999 * t for k, t in TOLERANCES.items()}
    assert disagreement([("A", _values()), ("B", _values(**near))]) == ((), ())
    assert disagreement([("A", _values(varus_valgus_deg=9.0))]) == ((), ())  # one: nothing
    assert disagreement([]) == ((), ())
    # the periaxial angle as the shortest turn: 179 and -179 deg are 2 deg apart
    assert disagreement([("A", _values(rotation_deg=179.0)),
                         ("B", _values(rotation_deg=-179.0))]) == ((), ())


def test_a_dof_beyond_its_tolerance_apart_is_not_measured():
    # regression (fracture study, seed 2, S04 configuration 2): LHDL and MC22_r were both
    # accepted, 8.6 deg apart in varus/valgus; the one kept was 14.8 deg off
    bad, why = disagreement([("LHDL", _values(varus_valgus_deg=-6.2)),
                             ("MC22_r", _values(varus_valgus_deg=2.4))])
    assert bad == ("varus_valgus_deg",) and len(why) == 1
    assert "LHDL and MC22_r" in why[0] and "8.6 apart" in why[0] and "5 tolerance" in why[0]
    # the largest pair is named; every DOF apart is listed once
    bad, why = disagreement([("A", _values(y_mm=0.0, leg_length_mm=0.0)),
                             ("B", _values(y_mm=10.5, leg_length_mm=12.0)),
                             ("C", _values(y_mm=-4.0, leg_length_mm=1.0))])
    assert bad == ("y_mm", "leg_length_mm") and "B and C" in why[0] and "14.5 apart" in why[0]


def test_a_periaxial_rotation_apart_takes_the_axes_turned_by_it():
    bad, _ = disagreement([("A", _values(rotation_deg=-8.0)), ("B", _values(rotation_deg=9.0))])
    assert bad == ROTATION_DEPENDENT
    assert "z_mm" not in bad and "leg_length_mm" not in bad


def _result(atlas, unreliable=(), **values):
    import numpy as np

    from kneenav.fracture.malalignment_result import MalalignmentResult

    m = Malalignment(**{k: values.get(k, 0.0) for k in DOF})
    within = {k: None if k in unreliable else abs(getattr(m, k)) <= TOLERANCES[k]
              for k in DOF}
    return MalalignmentResult(
        malalignment=m, leg_length_mm=values.get("leg_length_mm", 20.0),
        leg_length_sections_mm=20.0, z_registration_mm=0.0, side="right",
        tolerances=dict(TOLERANCES), within_tolerance=within, proximal_rms_mm=1.0,
        distal_rms_mm=1.0, scales=(1.0, 1.0, 1.0), input_to_frame=np.eye(4),
        distal_reduction=np.eye(4), displacement=np.eye(4), proximal_to_atlas=np.eye(4),
        atlas=atlas, mirrored=False, section_areas_mm2=(500.0, 500.0),
        comminution_volume_mm3=1e4, after_reduction=Contact(False, 0.0, 2.0),
        rotation_ambiguous=False, fits_converged=True, time_s=1.0,
        unreliable=tuple(unreliable), reasons=("an earlier reason",) if unreliable else ())


def test_the_kept_result_loses_the_dofs_the_atlases_disagree_on():
    a = _result("LHDL", varus_valgus_deg=-6.2, x_mm=3.0)
    b = _result("MC22_r", varus_valgus_deg=2.4, x_mm=4.0)
    kept = with_agreement(b, [a, b])
    assert not kept.accepted and kept.unreliable == ("varus_valgus_deg",)
    assert kept.within_tolerance["varus_valgus_deg"] is None
    assert kept.within_tolerance["x_mm"] is True and "disagree" in kept.reasons[0]
    assert kept.malalignment == b.malalignment and kept.atlas == "MC22_r"
    assert with_agreement(a, [a, _result("B", varus_valgus_deg=-5.0)]) is a  # they agree
    # the kept result's own unreliable DOFs and reasons stay
    c = _result("C", unreliable=("rotation_deg",), varus_valgus_deg=-6.2)
    kept = with_agreement(c, [c, b])
    assert kept.unreliable == ("varus_valgus_deg", "rotation_deg")
    assert kept.reasons[0] == "an earlier reason" and len(kept.reasons) == 2
