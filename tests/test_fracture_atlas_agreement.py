"""Accepted measurements with several atlases that disagree (kneenav.fracture.atlas_agreement)."""

from kneenav.fracture.atlas_agreement import disagreement, with_agreement
from kneenav.fracture.collision import Contact
from kneenav.fracture.decompose import DOF, TOLERANCES, Malalignment, shortest_turn_deg
from kneenav.fracture.malalignment_result import KEYS


def _values(**kw):
    return {k: 0.0 for k in KEYS} | kw


def test_measurements_within_their_tolerances_of_each_other_agree():
    near = {k: 0.999 * t for k, t in TOLERANCES.items()}
    assert disagreement([("A", _values()), ("B", _values(**near))]) == ()
    assert disagreement([("A", _values(varus_valgus_deg=9.0))]) == ()  # one: nothing
    assert disagreement([]) == ()
    # the periaxial angle as the shortest turn: 179 and -179 deg are 2 deg apart
    assert disagreement([("A", _values(rotation_deg=179.0)),
                         ("B", _values(rotation_deg=-179.0))]) == ()


def test_a_dof_beyond_its_tolerance_apart_is_a_reason():
    # regression (fracture study, seed 2, S04 configuration 2): LHDL and MC22_r were both
    # accepted, 8.6 deg apart in varus/valgus (-14.0 / -22.6; truth -7.8)
    why = disagreement([("LHDL", _values(varus_valgus_deg=-14.0)),
                        ("MC22_r", _values(varus_valgus_deg=-22.6))])
    assert len(why) == 1 and "LHDL and MC22_r disagree on varus/valgus" in why[0]
    assert "8.6 deg apart; tolerance 5 deg" in why[0] and "no DOF is measured" in why[0]
    # the pair furthest apart is named; every DOF apart gives one reason
    why = disagreement([("A", _values(y_mm=0.0, leg_length_mm=0.0)),
                        ("B", _values(y_mm=10.5, leg_length_mm=12.0)),
                        ("C", _values(y_mm=-4.0, leg_length_mm=1.0))])
    assert len(why) == 2 and "B and C disagree on AP translation" in why[0]
    assert "14.5 mm apart" in why[0] and "leg length" in why[1]
    # a value that is not a number cannot be shown to agree
    assert len(disagreement([("A", _values(x_mm=float("nan"))), ("B", _values())])) == 1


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


def test_the_kept_result_is_rejected_whole_when_the_atlases_disagree():
    a = _result("LHDL", varus_valgus_deg=-6.2, x_mm=3.0)
    b = _result("MC22_r", varus_valgus_deg=2.4, x_mm=4.0)
    kept = with_agreement(b, [a, b])
    assert not kept.accepted and kept.unreliable == KEYS
    assert all(v is None for v in kept.within_tolerance.values())
    assert "disagree on varus/valgus" in kept.reasons[0] and len(kept.reasons) == 1
    assert kept.malalignment == b.malalignment and kept.atlas == "MC22_r"
    assert with_agreement(a, [a, _result("B", varus_valgus_deg=-5.0)]) is a  # they agree
    # the kept result's own reasons stay first
    c = _result("C", unreliable=("rotation_deg",), varus_valgus_deg=-6.2)
    kept = with_agreement(c, [c, b])
    assert kept.reasons[0] == "an earlier reason" and len(kept.reasons) == 2


def test_a_label_result_is_judged_by_the_mesh_result_it_holds():
    from kneenav.fracture.labels import LabelMalalignment

    def label(r):
        return LabelMalalignment(result=r, pieces=None, leg_length_voxels_mm=20.0,
                                 section_areas_voxels_mm2=(500.0, 500.0),
                                 comminution_volume_voxels_mm3=1e4)

    a, b = label(_result("LHDL", varus_valgus_deg=-6.2)), label(_result("MC22_r"))
    kept = with_agreement(b, [a, b])
    assert isinstance(kept, LabelMalalignment) and not kept.accepted
    assert kept.result.unreliable == KEYS and kept.leg_length_voxels_mm == 20.0
    assert with_agreement(b, [b, label(_result("X", varus_valgus_deg=1.0))]) is b


def _dofs_named(why):
    from kneenav.fracture.decompose import LABELS

    return {k for k in KEYS for w in why if f"disagree on {LABELS[k].split(' (')[0]} " in w}


def test_the_disagreement_does_not_depend_on_the_order_or_a_common_shift():
    from hypothesis import given, settings
    from hypothesis import strategies as st

    # sixteenths of a mm / deg and whole shifts: every sum and difference exact, so a pair
    # exactly one tolerance apart stays exactly that far apart when shifted
    value = st.integers(-2720, 2720).map(lambda i: i / 16)
    estimate = st.fixed_dictionaries({k: value for k in KEYS})

    @settings(max_examples=200, deadline=None)
    @given(st.lists(estimate, min_size=2, max_size=4), st.randoms(), st.integers(-170, 170))
    def check(values, random, shift):
        named = [(f"atlas{i}", v) for i, v in enumerate(values)]
        why = _dofs_named(disagreement(named))
        shuffled = list(named)
        random.shuffle(shuffled)
        assert _dofs_named(disagreement(shuffled)) == why
        # every value moved by the same amount (angles turned by the same angle): the same
        moved = [(n, {k: x + shift for k, x in v.items()}) for n, v in named]
        assert _dofs_named(disagreement(moved)) == why
        # a DOF is named exactly when some pair is further apart than its tolerance
        for k in KEYS:
            xs = [v[k] for v in values]
            apart = max(abs(float(shortest_turn_deg(a - b)) if k.endswith("_deg") else a - b)
                        for a in xs for b in xs)
            assert (k in why) == (apart > TOLERANCES[k])

    check()


def test_a_side_any_atlas_found_wrong_rejects_the_kept_result():
    # review (2026-12-24): with two atlases, one rejected for the wrong side and the other
    # not flagged, the choice kept the other's accepted answer; the side is the scan's
    from dataclasses import replace

    from kneenav.fracture.atlas_agreement import with_side_agreement
    from kneenav.fracture.atlas_choice import choose_atlas
    from kneenav.fracture.handedness import SideCheck

    wrong = SideCheck("right", "condyles", 1.5, 0.6)
    flagged = replace(_result("A", unreliable=KEYS), side_check=wrong)
    kept = replace(_result("B"), side_check=SideCheck("right", "condyles", 1.2, 1.3))
    judged = with_side_agreement(kept, [flagged, kept])
    assert not judged.accepted and set(judged.unreliable) == set(KEYS)
    assert judged.reasons[-1].startswith("with the atlas A: the condyles in view fit")
    assert "check --side" in judged.reasons[-1]
    assert all(v is None for v in judged.within_tolerance.values())
    assert with_side_agreement(kept, [kept, _result("C")]) is kept  # nothing found
    by_name = {"A": flagged, "B": kept}

    class Named:
        def __init__(self, name):
            self.name = name

    r, trials = choose_atlas(lambda a: by_name[a.name], [Named("A"), Named("B")],
                             veto=with_side_agreement)
    assert r.atlas == "B" and not r.accepted and [t.accepted for t in trials] == [False, True]
