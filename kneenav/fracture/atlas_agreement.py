"""Several atlases that disagree: the answer depends on the atlas's shape.

One atlas's verdict cannot see that atlas's shape against the patient's (README, "Femoral
shaft fractures": accepted answers off by up to 14.8 deg in varus/valgus with nothing in the
fits to show it). With several atlases, two accepted measurements that differ in a DOF by
more than its clinical tolerance cannot both be within it: at least one is off by more than
half of it, and nothing says which. That DOF is then not measured; a periaxial rotation that
disagrees takes x, y, flexion/extension and varus/valgus with it (they are expressed in axes
turned by it). Measured on the fracture study's records, five seeds, the 40 cases both LHDL
and MC22_r accepted: the kept answer was outside the five tolerances in 11; the rule rejects
2 of them (varus/valgus 8.6 deg apart, y 10.2 mm apart) and no answer within them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace
from itertools import combinations

from .decompose import TOLERANCES, shortest_turn_deg
from .malalignment_result import KEYS, ROTATION_DEPENDENT, MalalignmentResult

__all__ = ["disagreement", "with_agreement"]


def disagreement(estimates: Sequence[tuple[str, Mapping]]) -> tuple[tuple, tuple]:
    """``(DOFs, reasons)`` on which accepted measurements ``(atlas name, values)`` differ
    by more than the clinical tolerance (``decompose.TOLERANCES``; angles as the shortest
    turn); fewer than two measurements: nothing."""
    bad, why = set(), []
    for k in KEYS:
        worst = None
        for (na, a), (nb, b) in combinations(estimates, 2):
            d = float(a[k]) - float(b[k])
            d = abs(float(shortest_turn_deg(d)) if k.endswith("_deg") else d)
            if d > TOLERANCES[k] and (worst is None or d > worst[0]):
                worst = (d, na, nb, float(a[k]), float(b[k]))
        if worst is None:
            continue
        d, na, nb, va, vb = worst
        bad |= set(ROTATION_DEPENDENT) if k == "rotation_deg" else {k}
        why.append(f"the atlases {na} and {nb} disagree on {k} ({va:.1f} against {vb:.1f}, "
                   f"{d:.1f} apart, more than its {TOLERANCES[k]:g} tolerance): the answer "
                   "depends on the atlas's shape, so it is not measured")
    return tuple(k for k in KEYS if k in bad), tuple(why)


def with_agreement(kept: MalalignmentResult,
                   accepted: Sequence[MalalignmentResult]) -> MalalignmentResult:
    """``kept`` with the DOFs on which the ``accepted`` measurements (kept among them)
    disagree marked unreliable, with the reasons; unchanged when they agree."""
    bad, why = disagreement([(r.atlas, r.as_dict()) for r in accepted])
    if not bad:
        return kept
    unreliable = tuple(k for k in KEYS if k in bad or k in kept.unreliable)
    within = {k: None if k in unreliable else v for k, v in kept.within_tolerance.items()}
    return replace(kept, unreliable=unreliable, reasons=tuple(kept.reasons) + why,
                   within_tolerance=within)
