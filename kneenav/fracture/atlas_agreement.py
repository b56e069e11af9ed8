"""Several atlases that disagree: the answer depends on the atlas's shape.

One atlas's verdict cannot see that atlas's shape against the patient's (README, "Femoral
shaft fractures": accepted answers off by up to 14.8 deg in varus/valgus with nothing in the
fits to show it). With several atlases, two accepted measurements that differ in a DOF by
more than its clinical tolerance cannot both be within it: at least one is off by more than
half of it, and nothing says which. The case then depends on the atlas's shape, and the
kept result is rejected whole: the other DOFs of the same fits are no better vouched for
(study seed 2, S04 configuration 2: LHDL and MC22_r 8.6 deg apart in varus/valgus agreed on
a y 12 mm off). Measured on the fracture study's records, five seeds, the 40 cases both LHDL and
MC22_r accepted: the kept answer was outside the five tolerances in 11; the rule rejects 2
of them and no answer within them.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from itertools import combinations

from .decompose import LABELS, TOLERANCES, shortest_turn_deg
from .malalignment_result import KEYS, MalalignmentResult

__all__ = ["disagreement", "with_agreement", "with_side_agreement"]


def disagreement(estimates: Sequence[tuple[str, Mapping]]) -> tuple[str, ...]:
    """Why accepted measurements ``(atlas name, values)`` cannot all be used: one reason per
    DOF (``KEYS``) on which two differ by more than its clinical tolerance
    (``decompose.TOLERANCES``; angles as the shortest turn; a non-finite value disagrees),
    naming the pair furthest apart; empty when they agree or fewer than two are given."""
    why = []
    for k in KEYS:
        worst = None
        for (na, a), (nb, b) in combinations(estimates, 2):
            d = float(a[k]) - float(b[k])
            d = abs(float(shortest_turn_deg(d)) if k.endswith("_deg") else d)
            if not d <= TOLERANCES[k] and (worst is None or not d <= worst[0]):
                worst = (d, na, nb, float(a[k]), float(b[k]))
        if worst is not None:
            d, na, nb, va, vb = worst
            name, unit = LABELS[k].split(" (")[0], "deg" if k.endswith("_deg") else "mm"
            why.append(f"the accepted atlases {na} and {nb} disagree on {name} ({va:.1f} "
                       f"against {vb:.1f} {unit}, {d:.1f} {unit} apart; tolerance "
                       f"{TOLERANCES[k]:g} {unit}): the answer depends on the atlas's shape, "
                       "so no DOF is measured")
    return tuple(why)


def _judged(kept, results: Sequence, reasons: Callable):
    """``kept`` (a :class:`MalalignmentResult`, or a result holding one as ``.result``, as
    the label input's) rejected whole with ``reasons(kept, results)``, if any; else
    ``kept`` itself."""
    if not isinstance(kept, MalalignmentResult):
        judged = _judged(kept.result, [r.result for r in results], reasons)
        return kept if judged is kept.result else replace(kept, result=judged)
    why = reasons(kept, results)
    if not why:
        return kept
    return replace(kept, unreliable=KEYS, reasons=tuple(kept.reasons) + tuple(why),
                   within_tolerance={k: None for k in kept.within_tolerance})


def with_agreement(kept, accepted: Sequence):
    """``kept`` (a :class:`MalalignmentResult`, or a result holding one as ``.result``, as
    the label input's) rejected whole, with the reasons, when the ``accepted`` measurements
    (kept among them) disagree; unchanged when they agree."""
    return _judged(kept, accepted,
                   lambda _, rs: disagreement([(r.atlas, r.as_dict()) for r in rs]))


def with_side_agreement(kept, results: Sequence):
    """``kept`` (as in :func:`with_agreement`) rejected whole when any atlas's measurement
    (accepted or not, kept among them) found the other side's femoral head or condyles
    (:mod:`kneenav.fracture.handedness`): which side the scan shows is a fact about the
    scan, not about one atlas; unchanged otherwise."""
    return _judged(kept, results, lambda k, rs: [
        f"with the atlas {r.atlas}: {r.side_check.reason()}" for r in rs
        if r is not k and r.side_check is not None and r.side_check.other_side])
