"""Choosing among several atlases by the proximal fit (kneenav.fracture.atlas_choice)."""

from types import SimpleNamespace

import pytest

from kneenav.errors import KneenavError
from kneenav.fracture.atlas_choice import choose_atlas


def _atlases(*names):
    return [SimpleNamespace(name=n) for n in names]


def test_the_lowest_proximal_rms_wins_and_failures_are_recorded():
    rms = {"A": 1.9, "B": 0.8, "C": None}

    def measure(atlas):
        if rms[atlas.name] is None:
            raise KneenavError("no fracture surface found")
        return SimpleNamespace(proximal_rms_mm=rms[atlas.name], atlas=atlas.name)

    best, trials = choose_atlas(measure, _atlases("A", "B", "C"))
    assert best.atlas == "B"
    assert [t.atlas for t in trials] == ["A", "B", "C"]
    assert trials[2].error == "no fracture surface found" and trials[2].proximal_rms_mm is None
    assert trials[0].to_dict() == {"atlas": "A", "proximal_rms_mm": 1.9, "accepted": True,
                                   "error": None}


def test_an_accepted_measurement_is_kept_before_a_better_fitting_rejected_one():
    fits = {"A": (0.7, False), "B": (0.9, True), "C": (1.2, True)}

    def measure(atlas):
        rms, ok = fits[atlas.name]
        return SimpleNamespace(proximal_rms_mm=rms, accepted=ok, atlas=atlas.name)

    best, trials = choose_atlas(measure, _atlases("A", "B", "C"))
    assert best.atlas == "B" and [t.accepted for t in trials] == [False, True, True]
    fits["B"] = (0.9, False)
    fits["C"] = (1.2, False)  # none accepted: the lowest RMS, rejected as it is
    best, _ = choose_atlas(measure, _atlases("A", "B", "C"))
    assert best.atlas == "A" and not best.accepted


def test_every_atlas_failing_or_none_given_is_an_error():
    def fail(atlas):
        raise KneenavError(f"{atlas.name} broke")

    with pytest.raises(KneenavError, match="no atlas could measure.*A: A broke; B: B broke"):
        choose_atlas(fail, _atlases("A", "B"))
    with pytest.raises(KneenavError, match="^A broke$"):  # one atlas: its own error
        choose_atlas(fail, _atlases("A"))
    with pytest.raises(KneenavError, match="at least one atlas"):
        choose_atlas(fail, [])


def test_accepted_atlases_that_disagree_are_judged_against_each_other():
    calls = []

    def measure(atlas):
        return SimpleNamespace(proximal_rms_mm={"A": 1.2, "B": 0.9, "C": 1.0}[atlas.name],
                               accepted=atlas.name != "C", atlas=atlas.name)

    def agree(kept, accepted):
        calls.append((kept.atlas, [r.atlas for r in accepted]))
        return SimpleNamespace(**{**vars(kept), "accepted": False})

    best, _ = choose_atlas(measure, _atlases("A", "B", "C"), agree=agree)
    assert calls == [("B", ["A", "B"])] and not best.accepted  # C (rejected) not asked
    calls.clear()
    best, _ = choose_atlas(measure, _atlases("B", "C"), agree=agree)  # one accepted
    assert calls == [] and best.accepted
