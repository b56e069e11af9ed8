"""Whether a registration can be trusted: a frozen policy and the verdict it gives.

Every registration the method returns carries a :class:`Verdict`: accepted, or rejected
with the reasons, judged by a :class:`QualityPolicy` (documented thresholds, frozen so a
study or a session records exactly which policy judged it). The checks are computed on
the atlas surface in atlas millimetres from the points actually registered:

* the fit: RMS closest-point distance, the fraction of points within
  ``inlier_distance_mm`` of the atlas, ICP's own correspondence count and convergence;
* the start: a registration that began from no start pose at all (identity) is rejected,
  since ICP then finds whatever minimum is nearest to the tracker's origin;
* the layout (when region labels are given): required regions present and not thin,
  enough well-covered regions, points not nearly coplanar;
* the shape: every scale of the whole transform within ``scale_range`` (no femur is 25 %
  off the atlas), so a degenerate affine fit with a tiny RMS is not accepted;
* the basin: a multi-start that found a lower minimum elsewhere (see
  :mod:`kneenav.method.basin`) rejects the result it could not reconcile;
* any refused stage.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import KneenavError
from ..registration import RegistrationResult
from ..surface import Surface
from ..transforms import apply

__all__ = ["QualityPolicy", "Verdict", "RegionQuality", "assess", "DEFAULT_POLICY",
           "PROTOCOL_REGIONS"]

#: regions the protocol digitizes: a registration missing any of them is rejected
PROTOCOL_REGIONS = (
    "anterior",
    "lateral",
    "medial",
    "posterior_medial_condyle",
    "posterior_lateral_condyle",
)


@dataclass(frozen=True)
class QualityPolicy:
    """The acceptance thresholds (mm, atlas frame). Defaults are the navigation policy."""

    #: accept only if the RMS closest-point distance is at most this
    max_rms_mm: float = 1.5
    #: a point within this distance of the registered atlas surface is an inlier ...
    inlier_distance_mm: float = 3.0
    #: ... and at least this fraction of points must be inliers
    min_inlier_fraction: float = 0.90
    #: fewer points than this in total: rejected
    min_points: int = 30
    #: every scale of the whole transform must lie in this range
    scale_range: tuple[float, float] = (0.80, 1.25)
    #: smallest / largest principal spread of the points below this: nearly coplanar
    min_planarity: float = 0.10
    #: ICP must have converged (not stopped at its iteration cap)
    require_converged: bool = True
    #: a registration that began from no start pose (identity) is rejected
    require_start: bool = True
    #: with region labels: these must be present ...
    required_regions: tuple[str, ...] = PROTOCOL_REGIONS
    #: ... each with at least this many points ...
    min_region_points: int = 15
    #: ... and at least this many regions that well covered
    min_regions: int = 3

    def __post_init__(self) -> None:
        def number(name, lo=0.0, hi=np.inf, integer=False):
            v = getattr(self, name)
            ok = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
            if not ok or not np.isfinite(v) or not lo <= v <= hi or (integer and v != int(v)):
                kind = "a whole number" if integer else "a number"
                raise KneenavError(f"QualityPolicy {name} must be {kind} in [{lo:g}, {hi:g}], "
                                   f"got {v!r}")

        number("max_rms_mm")
        number("inlier_distance_mm")
        number("min_inlier_fraction", 0.0, 1.0)
        number("min_points", integer=True)
        number("min_planarity", 0.0, 1.0)
        number("min_region_points", integer=True)
        number("min_regions", integer=True)
        sr = self.scale_range
        if (not isinstance(sr, (tuple, list)) or len(sr) != 2
                or not all(isinstance(x, (int, float)) and np.isfinite(x) for x in sr)
                or not 0 < sr[0] <= 1 <= sr[1]):
            raise KneenavError(f"QualityPolicy scale_range must be (low, high) with 0 < low <= 1 "
                               f"<= high, got {sr!r}")
        for name in ("require_converged", "require_start"):
            if not isinstance(getattr(self, name), bool):
                raise KneenavError(f"QualityPolicy {name} must be True or False, got "
                                   f"{getattr(self, name)!r}")
        if isinstance(self.required_regions, str) or not all(
                isinstance(r, str) for r in self.required_regions):
            raise KneenavError("QualityPolicy required_regions must be a tuple of region names, "
                               f"got {self.required_regions!r}")

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(self).items()}


DEFAULT_POLICY = QualityPolicy()


@dataclass(frozen=True)
class RegionQuality:
    n_points: int
    rms_mm: float  #: RMS distance to the registered atlas surface (atlas mm)
    max_mm: float


@dataclass(frozen=True)
class Verdict:
    """Whether the registration can be trusted, and why not."""

    accepted: bool
    reasons: tuple[str, ...]  #: why it was rejected (empty when accepted)
    warnings: tuple[str, ...]
    rms_mm: float
    inlier_fraction: float  #: points within the policy's inlier distance of the atlas
    n_points: int
    converged: bool
    scales: tuple[float, ...]
    regions: dict = field(default_factory=dict)  #: region -> RegionQuality
    missing_regions: tuple[str, ...] = ()
    thin_regions: tuple[str, ...] = ()
    degenerate: bool = False
    planarity: float = float("nan")

    @property
    def status(self) -> str:
        return "accepted" if self.accepted else "rejected"

    def rejected(self, *reasons: str) -> Verdict:
        """This verdict with more reasons to reject."""
        from dataclasses import replace

        return replace(self, accepted=False, reasons=self.reasons + tuple(reasons))

    def to_dict(self) -> dict:
        return {
            "status": self.status,
            "accepted": self.accepted,
            "reasons": list(self.reasons),
            "warnings": list(self.warnings),
            "rms_mm": self.rms_mm,
            "inlier_fraction": self.inlier_fraction,
            "n_points": self.n_points,
            "converged": self.converged,
            "scales": list(self.scales),
            "regions": {k: vars(v) for k, v in self.regions.items()},
            "missing_regions": list(self.missing_regions),
            "thin_regions": list(self.thin_regions),
            "degenerate": self.degenerate,
            "planarity": self.planarity,
        }

    def summary(self) -> str:
        head = "ACCEPT" if self.accepted else "REJECT"
        s = (
            f"{head}: RMS {self.rms_mm:.2f} mm, {self.n_points} points, "
            f"inliers {100 * self.inlier_fraction:.0f}%"
        )
        if self.reasons:
            s += "; " + "; ".join(self.reasons)
        if self.warnings:
            s += "; warning: " + "; ".join(self.warnings)
        return s


def planarity(P: np.ndarray) -> float:
    """Smallest / largest principal spread of the points (0: coplanar)."""
    if len(P) < 4:
        return 0.0
    s = np.linalg.svd(P - P.mean(axis=0), compute_uv=False)
    return float(s[-1] / s[0]) if s[0] > 0 else 0.0


def assess(
    result: RegistrationResult,
    points: np.ndarray,
    surface: Surface,
    *,
    labels=None,
    policy: QualityPolicy = DEFAULT_POLICY,
    has_start: bool = True,
) -> Verdict:
    """Judge ``result`` (points -> atlas ``surface``) by ``policy``.

    ``labels``: the digitization region of each point (enables the layout checks);
    ``has_start``: False when the registration began from no start pose.
    """
    P = np.asarray(points, dtype=float)
    reasons, warnings = [], []
    X = apply(result.transform, P)
    dist = getattr(surface, "distances", None)  # exact; warm from the last ICP query
    d = dist(X) if dist is not None else surface.closest(X).distances
    regions: dict[str, RegionQuality] = {}
    missing: tuple[str, ...] = ()
    thin: tuple[str, ...] = ()
    well: list[str] = []
    if labels is not None:
        lab = np.asarray(labels)
        for r in dict.fromkeys(lab.tolist()):
            dr = d[lab == r]
            regions[r] = RegionQuality(int(len(dr)), float(np.sqrt(np.mean(dr**2))),
                                       float(dr.max()))
        missing = tuple(r for r in policy.required_regions if r not in regions)
        thin = tuple(r for r in policy.required_regions
                     if r in regions and regions[r].n_points < policy.min_region_points)
        well = [r for r, q in regions.items() if q.n_points >= policy.min_region_points]
    rms = float(np.sqrt(np.mean(d**2)))
    inl = float(np.mean(d <= policy.inlier_distance_mm))
    flat = planarity(P)
    degenerate = flat < policy.min_planarity or (labels is not None and len(well) < 2)
    scales = tuple(float(s) for s in result.scales)
    if not has_start and policy.require_start:
        reasons.append(
            "no start pose: registered from the identity, so ICP found whatever minimum "
            "lies nearest the tracker's origin; start from the digitized landmarks "
            "(--landmarks) or give a start pose (--init)"
        )
    if len(P) < policy.min_points:
        reasons.append(f"only {len(P)} points (need {policy.min_points})")
    if policy.require_converged and not result.converged:
        reasons.append(f"ICP did not converge in {result.iterations} iterations")
    if rms > policy.max_rms_mm:
        reasons.append(f"RMS {rms:.2f} mm > {policy.max_rms_mm} mm")
    if inl < policy.min_inlier_fraction:
        reasons.append(
            f"only {100 * inl:.0f}% of points within {policy.inlier_distance_mm} mm of the "
            f"atlas (need {100 * policy.min_inlier_fraction:.0f}%)"
        )
    if result.inlier_fraction < policy.min_inlier_fraction:
        reasons.append(
            f"ICP kept only {100 * result.inlier_fraction:.0f}% of points as correspondences"
        )
    if missing:
        reasons.append("missing regions: " + ", ".join(missing))
    if thin:
        reasons.append(f"thin regions (< {policy.min_region_points} points): " + ", ".join(thin))
    if labels is not None and len(well) < policy.min_regions:
        reasons.append(
            f"points cover {len(well)} region(s); need at least {policy.min_regions} with "
            f"{policy.min_region_points}+ points"
        )
    if degenerate:
        msg = (
            f"degenerate point layout (planarity {flat:.3f} < {policy.min_planarity})"
            if flat < policy.min_planarity
            else "degenerate point layout (all points in one region)"
        )
        reasons.append(msg + ": the fit is not constrained in every direction")
    lo, hi = policy.scale_range
    if scales and not (lo <= min(scales) and max(scales) <= hi):
        reasons.append(
            f"implausible scales {', '.join(f'{s:.3f}' for s in scales)} (allowed {lo}-{hi})"
        )
    for r, q in regions.items():
        if q.rms_mm > 2 * policy.max_rms_mm:
            warnings.append(f"region {r} fits poorly (RMS {q.rms_mm:.2f} mm)")
    return Verdict(
        accepted=not reasons,
        reasons=tuple(reasons),
        warnings=tuple(warnings),
        rms_mm=rms,
        inlier_fraction=inl,
        n_points=int(len(P)),
        converged=bool(result.converged),
        scales=scales,
        regions=regions,
        missing_regions=missing,
        thin_regions=thin,
        degenerate=bool(degenerate),
        planarity=flat,
    )
