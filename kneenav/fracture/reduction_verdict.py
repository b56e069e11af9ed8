"""Whether a planned reduction can be trusted: a frozen policy and its :class:`Verdict`.

A reduction is accepted only when every check passes (the reasons of a rejection are kept):

* **fit**: the symmetric inlier RMS of the two fracture surfaces at the planned pose is at
  most ``max_rms_mm``. On the simulated two-fragment cases it lay at 0.38-0.55 mm (the
  CT's noise on rough faces); a fracture whose third fragment went unnoticed fitted at 0.66;
* **overlap**: at least ``min_overlap`` of one fragment's fracture surface lies within the
  pairing distance of the other's (the better of the two faces: an extracted face may hold
  flaring cortex that meets nothing, e.g. 34% of a proximal face on a plan 0.13 mm /
  0.56 deg from the truth; the better face was 0.62-1.0 on the two-fragment cases). A wedge
  between the fragments, or a pose that only touches the faces at their rims, leaves less:
  a 3 mm crop wedge case fitted as two fragments, 12.6 mm / 70.8 deg off, met 39% / 47%,
  which the former default of 0.40 accepted;
* **interpenetration**: the reduced fragments overlap by at most ``max_interpenetration_mm``
  (median depth of the overlapping vertices, see :func:`kneenav.fracture.reduction.contact`);
* **ambiguity**: no other start reached a pose more than 1 mm / 1 deg away that scores
  nearly as well (see :mod:`kneenav.fracture.fracture_fit`); the surgeon must then choose.

A wedge fracture's plan (:mod:`kneenav.fracture.assembly`) passes these checks for the
distal fragment's fit (against the proximal fracture surface and the reduced wedge) and
besides:

* **wedge fit**: the wedge's joint fit RMS is at most ``max_rms_mm``; at least
  ``min_overlap`` of its proximal-facing face meets the proximal fracture surface *and* of
  its distal-facing face the reduced distal one (the second is a check its own fit onto
  the proximal fragment never saw: a wrong wedge, or one placed wrong, fails it);
* **wedge ambiguity**: as for the distal fragment, among the wedge's starts;
* **interpenetration** of every pair of reduced pieces (proximal, distal, wedge).

A warning (not a rejection): when more than ``warn_touching`` of the distal fracture surface
lay within 1 mm of the proximal fragment *as scanned*, the CT does not resolve the two faces
there and their surfaces are distorted; on the study's small displacements those cases erred
0.48-0.89 deg (mean 0.73) against 0.14-0.73 deg (mean 0.34) for the others.

The thresholds were set from the simulated study's measured distributions (documented
above); they are a policy, recorded with every reduction.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..method.verdict import Verdict
from .fracture_fit import FragmentFit

__all__ = ["ReductionPolicy", "DEFAULT_REDUCTION_POLICY", "judge_reduction"]


@dataclass(frozen=True)
class ReductionPolicy:
    """Acceptance thresholds of a planned reduction (mm)."""

    max_rms_mm: float = 0.65
    min_overlap: float = 0.60
    max_interpenetration_mm: float = 0.5
    reject_ambiguous: bool = True
    #: warn when more than this share of the distal fracture surface touched (< 1 mm) the
    #: proximal fragment in the scan
    warn_touching: float = 0.30

    def to_dict(self) -> dict:
        return dict(vars(self))


DEFAULT_REDUCTION_POLICY = ReductionPolicy()


def _wedge_reasons(wedge, policy: ReductionPolicy) -> list[str]:
    out = []
    rms = wedge.joint.rms_mm if wedge.joint is not None else wedge.fit.best.refinement.rms_mm
    if not rms <= policy.max_rms_mm:
        out.append(f"the wedge fits its neighbours with RMS {rms:.2f} mm > "
                   f"{policy.max_rms_mm} mm: a wrong pose or a wrong wedge")
    for side, share in (("proximal", wedge.proximal_meeting),
                        ("distal", wedge.distal_meeting)):
        if not share >= policy.min_overlap:
            out.append(f"only {100 * share:.0f}% of the wedge's {side}-facing fracture surface "
                       f"meets the {side} fragment (need {100 * policy.min_overlap:.0f}%): the "
                       "wedge does not fit between the fragments as planned")
    if wedge.fit.rivals and policy.reject_ambiguous:
        s, score, mm, deg = max(wedge.fit.rivals, key=lambda r: r[1])
        out.append(f"ambiguous wedge: start {s} reached a pose {mm:.1f} mm / {deg:.1f} deg "
                   f"away that scores {score:.3f} against {wedge.fit.best.score:.3f}")
    return out


def judge_reduction(fit: FragmentFit, interpenetration_mm: float, *,
                    touching: float = 0.0,
                    policy: ReductionPolicy = DEFAULT_REDUCTION_POLICY,
                    wedge=None, contacts: dict | None = None) -> Verdict:
    """The verdict on the chosen candidate of ``fit`` and the reduced fragments' overlap;
    ``touching``: share of the distal fracture surface within 1 mm of the proximal
    fragment as scanned; ``wedge``: a :class:`~kneenav.fracture.assembly.WedgeFit`;
    ``contacts``: interpenetration depth (mm) per pair of reduced pieces."""
    ref = fit.best.refinement
    reasons, warnings = [], []
    if not ref.rms_mm <= policy.max_rms_mm:
        reasons.append(
            f"the fracture surfaces fit with RMS {ref.rms_mm:.2f} mm > {policy.max_rms_mm} mm: "
            "the faces do not match (a wrong pose, or a third fragment between them)")
    best_overlap = max(ref.distal_fraction, ref.proximal_fraction)
    if not best_overlap >= policy.min_overlap:
        reasons.append(
            f"only {100 * ref.distal_fraction:.0f}% of the distal and "
            f"{100 * ref.proximal_fraction:.0f}% of the proximal fracture surface meet the "
            f"other fragment (need {100 * policy.min_overlap:.0f}% of one): a wedge between "
            "them or a wrong pose")
    pairs = contacts if contacts else {"": interpenetration_mm}
    for pair, depth in pairs.items():
        if depth > policy.max_interpenetration_mm:
            which = f" ({pair})" if pair else ""
            reasons.append(
                f"the reduced fragments{which} interpenetrate by {depth:.2f} mm > "
                f"{policy.max_interpenetration_mm} mm")
    if wedge is not None:
        reasons += _wedge_reasons(wedge, policy)
    if fit.rivals and policy.reject_ambiguous:
        s, score, mm, deg = max(fit.rivals, key=lambda r: r[1])
        reasons.append(
            f"ambiguous: start {s} reached a pose {mm:.1f} mm / {deg:.1f} deg away that "
            f"scores {score:.3f} against {fit.best.score:.3f}; check both by eye")
    if touching > policy.warn_touching:
        warnings.append(
            f"{100 * touching:.0f}% of the distal fracture surface touched the proximal "
            "fragment in the scan (< 1 mm): the CT does not resolve the faces there; such "
            "plans erred 0.5-1.2 deg about the shaft on synthetic CTs: check the rotation")
    if not ref.converged:
        warnings.append(f"the symmetric refinement stopped at {ref.iterations} iterations")
    return Verdict(
        accepted=not reasons, reasons=tuple(reasons), warnings=tuple(warnings),
        rms_mm=float(ref.rms_mm),
        inlier_fraction=float(best_overlap),
        n_points=0 if fit.best.fine is None else int(fit.best.fine.n_points),
        converged=bool(ref.converged), scales=(1.0, 1.0, 1.0),
    )
