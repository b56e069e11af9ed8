"""Several atlases, one measurement: keep the atlas whose proximal fit is best.

An atlas's femoral version (and shaft shape) differs from the patient's, and that
difference becomes rotation error. With more than one atlas, the one that fits the proximal
fragment best (lowest proximal 9-DOF RMS; no truth used) is kept. Measured on the 27-case
study (README, "Femoral shaft fractures"): of the LHDL CT and the MC22 MRI femur, the better
result kept by :func:`atlas_rank` gave 25 of 27 cases within the x, y, leg-length,
flexion/extension and varus/valgus tolerances, against 16 of 27 (LHDL) and 19 of 24 (MC22_r)
alone; 10 of 12 where neither atlas is the patient's base bone. Accepted results that
disagree beyond a tolerance are judged by :mod:`kneenav.fracture.atlas_agreement`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from ..errors import KneenavError

__all__ = ["AtlasTrial", "atlas_rank", "choose_atlas"]


@dataclass(frozen=True)
class AtlasTrial:
    """One atlas tried: its name, its proximal fit RMS (mm) and verdict, or why it failed."""

    atlas: str
    proximal_rms_mm: float | None
    error: str | None = None
    accepted: bool | None = None

    def to_dict(self) -> dict:
        return {"atlas": self.atlas, "proximal_rms_mm": self.proximal_rms_mm,
                "accepted": self.accepted, "error": self.error}


def atlas_rank(accepted: bool, proximal_rms_mm: float) -> tuple:
    """The order in which several atlases' results are kept (lowest first): an accepted
    measurement before a rejected one, then the lowest proximal RMS."""
    return (not accepted, float(proximal_rms_mm))


def choose_atlas(measure: Callable, atlases: Sequence, *,
                 rms: Callable = lambda r: r.proximal_rms_mm,
                 agree: Callable | None = None,
                 veto: Callable | None = None) -> tuple[object, tuple]:
    """Run ``measure(atlas)`` for each atlas; return (the accepted result with the lowest
    proximal RMS, else the rejected one with the lowest; the :class:`AtlasTrial` of every
    atlas in the order given). A result's ``accepted`` attribute is its verdict (none:
    accepted). An atlas whose run raises a :class:`KneenavError` is recorded and skipped; if
    every one fails, the first failure is raised with all the reasons. ``agree(kept,
    accepted results)``, called when two or more were accepted, returns the kept result
    judged against the others (:func:`kneenav.fracture.atlas_agreement.with_agreement`);
    ``veto(kept, every result)``, called when two or more atlases measured, returns the kept
    result judged by what any of them found about the scan itself
    (:func:`kneenav.fracture.atlas_agreement.with_side_agreement`)."""
    if not atlases:
        raise KneenavError("give at least one atlas")
    if len(atlases) == 1:  # nothing to choose: its own errors, unchanged
        result = measure(atlases[0])
        return result, (AtlasTrial(str(getattr(atlases[0], "name", "atlas")),
                                   float(rms(result)), None,
                                   bool(getattr(result, "accepted", True))),)
    best, best_rank, trials, accepted, results = None, None, [], [], []
    for atlas in atlases:
        name = str(getattr(atlas, "name", "atlas"))
        try:
            result = measure(atlas)
        except KneenavError as exc:
            trials.append(AtlasTrial(name, None, str(exc)))
            continue
        results.append(result)
        ok = bool(getattr(result, "accepted", True))
        trials.append(AtlasTrial(name, float(rms(result)), None, ok))
        if ok:
            accepted.append(result)
        rank = atlas_rank(ok, rms(result))
        if best_rank is None or rank < best_rank:
            best, best_rank = result, rank
    if best is None:
        raise KneenavError("no atlas could measure this case: "
                           + "; ".join(f"{t.atlas}: {t.error}" for t in trials))
    if agree is not None and len(accepted) > 1:
        best = agree(best, accepted)
    if veto is not None and len(results) > 1:
        best = veto(best, results)
    return best, tuple(trials)
