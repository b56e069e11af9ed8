"""The method, assembled once: start pose -> rigid ICP -> basin check -> affine ICP -> verdict.

Navigation, the studies and the command line all call :func:`run_method`; none assembles
the stages itself. The result records every stage with a status (``done``, ``refused``
with the reason, or ``skipped``): a refused affine stage keeps its rigid stage, and the
verdict is then a rejection naming the refusal.

Left and right, one strategy everywhere: the **patient is mirrored** onto the atlas (the
initial alignment reflects a left patient across its own sagittal plane when the atlas is
right, and vice versa), so every transform refers to the atlas *as shipped*: ``transform``
maps patient points (the tracker's reference frame or the scan's LPS coordinates, mm) into
the shipped atlas's coordinates, and its inverse carries the shipped atlas mesh, its
landmarks and its plan into the patient. For a mirrored patient the transform has a
negative determinant; every rigid stage's own update is still a proper rigid motion.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace

import numpy as np

from ..anatomy.landmarks import FemurLandmarks
from ..anatomy.regions import nearest_regions
from ..errors import KneenavError
from ..registration import RegistrationResult, get_model, next_stage, rigid_icp
from ..transforms import as_points, as_transform, invert
from .alignment import initial_alignment
from .basin import DEFAULT_BASIN_SEARCH, BasinCheck, BasinSearch, _subsample, check_basin
from .verdict import DEFAULT_POLICY, QualityPolicy, Verdict, assess

__all__ = ["Stage", "MethodResult", "AtlasView", "run_method", "rigid_stage", "START_SOURCES",
           "COARSE_POINTS"]

#: how a start pose was obtained
START_SOURCES = ("landmarks", "given", "warm", "none")


@dataclass(frozen=True, eq=False)
class AtlasView:
    """An atlas as the method needs it (surface, landmarks, name), e.g. inside a study
    worker that rebuilt the surface from plain arrays."""

    surface: object
    landmarks: FemurLandmarks | None
    name: str


@dataclass(frozen=True, eq=False)
class Stage:
    """One stage of the method: ``done`` (with its result), ``refused`` (with the reason)
    or ``skipped``."""

    name: str
    status: str
    result: RegistrationResult | None = None
    reason: str = ""

    def to_dict(self) -> dict:
        return {"name": self.name, "status": self.status, "reason": self.reason,
                "result": None if self.result is None else self.result.to_dict()}


@dataclass(frozen=True, eq=False)
class MethodResult:
    """The method's outcome for one set of digitized points.

    ``registration`` is the last stage that finished (the affine stage, or the rigid one
    when the affine stage was refused); ``patient_to_atlas`` its transform (patient points
    -> shipped atlas coordinates, mm); ``verdict`` says whether it may be used.
    """

    atlas_name: str
    start: np.ndarray
    start_source: str
    mirrored: bool
    stages: tuple[Stage, ...]
    verdict: Verdict
    basin: BasinCheck | None = None
    policy: QualityPolicy = field(default=DEFAULT_POLICY, repr=False)

    @property
    def accepted(self) -> bool:
        return self.verdict.accepted

    def stage(self, name: str) -> Stage:
        for s in self.stages:
            if s.name == name:
                return s
        raise KneenavError(f"no stage {name!r}; stages are {[s.name for s in self.stages]}")

    @property
    def rigid(self) -> RegistrationResult:
        return self.stages[0].result

    @property
    def registration(self) -> RegistrationResult:
        done = [s.result for s in self.stages if s.status == "done"]
        return done[-1]

    @property
    def refused(self) -> Stage | None:
        """The first refused stage, if any."""
        return next((s for s in self.stages if s.status == "refused"), None)

    @property
    def patient_to_atlas(self) -> np.ndarray:
        """The registration's 4 x 4 (patient -> atlas), accepted or not: for residuals,
        plots and studies; what carries the plan to the patient is :attr:`atlas_to_patient`."""
        return self.registration.transform

    @property
    def atlas_to_patient(self) -> np.ndarray:
        """The 4 x 4 that carries the atlas and its plan to the patient; a rejected
        registration has none (KneenavError with the verdict's reasons)."""
        if not self.verdict.accepted:
            raise KneenavError("the registration was rejected, so it must not carry the plan to "
                               "the patient: " + "; ".join(self.verdict.reasons)
                               + " (patient_to_atlas keeps the rejected transform for review)")
        return invert(self.registration.transform)

    @property
    def total_time_s(self) -> float:
        t = sum(s.result.time_s for s in self.stages if s.result is not None)
        return t + (self.basin.time_s if self.basin is not None else 0.0)

    def to_dict(self) -> dict:
        return {
            "convention": "transform maps patient points (mm; LPS for scans) into the "
                          "shipped atlas's coordinates; its inverse is atlas_to_patient",
            "atlas": self.atlas_name,
            "verdict": self.verdict.to_dict(),
            "transform": self.patient_to_atlas.tolist(),
            "start_source": self.start_source,
            "start": self.start.tolist(),
            "mirrored": self.mirrored,
            "stages": [s.to_dict() for s in self.stages],
            "basin": None if self.basin is None else self.basin.to_dict(),
            "policy": self.policy.to_dict(),
        }


def _atlas_parts(atlas):
    surface = getattr(atlas, "surface", None)
    if surface is None:
        raise KneenavError(f"expected a kneenav Atlas (surface + landmarks), got "
                           f"{type(atlas).__name__}")
    return surface, getattr(atlas, "landmarks", None), str(getattr(atlas, "name", "atlas"))


#: the keyword options run_method passes on to every ICP stage
ICP_OPTIONS = ("max_iterations", "tolerance", "trim_fraction", "max_distance_mm", "accelerate")


def _check_arguments(landmarks, policy, basin, options) -> None:
    """One KneenavError for an argument of the wrong kind (before any work)."""
    if landmarks is not None and not isinstance(landmarks, FemurLandmarks):
        raise KneenavError(f"landmarks must be the patient's FemurLandmarks (e.g. from "
                           f"kneenav.read_landmarks), got {type(landmarks).__name__}")
    if not isinstance(policy, QualityPolicy):
        raise KneenavError(f"policy must be a kneenav.method.QualityPolicy, got "
                           f"{type(policy).__name__}; e.g. QualityPolicy(max_rms_mm=1.5)")
    if basin is not None and not isinstance(basin, BasinSearch):
        raise KneenavError(f"basin must be a kneenav.method.BasinSearch or None (no basin "
                           f"check), got {basin!r}")
    unknown = sorted(set(options) - set(ICP_OPTIONS))
    if unknown:
        raise KneenavError(f"unknown option(s) {', '.join(unknown)} for run_method; the ICP "
                           f"options are {', '.join(ICP_OPTIONS)}")


#: the rigid stage may first converge on this many evenly spread points (coarse), then on
#: all of them from there with the same stopping rule; 0 (the default): no coarse pass. 250
#: measured 1.5-1.8x less CPU per rigid stage at the same minima and verdicts (issue 12), but
#: moved the 300-trial check's TREs by up to 0.034 deg, beyond the 0.028 deg the method
#: reproduces under a 1e-9 mm atlas jitter, so it is not the default
COARSE_POINTS = 0
#: the coarse pass stops when the RMS falls by less than this fraction in one iteration
COARSE_TOLERANCE = 1e-3


def rigid_stage(points, surface, start, *, coarse_points: int | None = None,
                **options) -> RegistrationResult:
    """The method's rigid stage: rigid ICP on ``coarse_points`` (default
    :data:`COARSE_POINTS`) evenly spread points (every k-th) from ``start``, then on all
    points from where that converged, with the caller's stopping rule. The far-off first
    iterations, whose closest points cannot be warm-started, then cost a quarter (see
    :data:`COARSE_POINTS`). Without a coarse pass (the default; too few points, outlier
    rejection, or its failure) it is rigid ICP from ``start``.

    The result is the all-points run (its RMS history and iterations), with ``init`` the
    method's start and ``time_s`` both passes."""
    n = COARSE_POINTS if coarse_points is None else int(coarse_points)
    P = np.asarray(points, dtype=float)
    rejecting = options.get("trim_fraction") is not None or \
        options.get("max_distance_mm") is not None
    if n <= 0 or len(P) < 2 * n or rejecting:
        return rigid_icp(P, surface, start, **options)
    coarse_opts = dict(options, tolerance=max(COARSE_TOLERANCE, options.get("tolerance", 0.0)))
    try:
        coarse = rigid_icp(_subsample(P, n), surface, start, **coarse_opts)
    except KneenavError:
        return rigid_icp(P, surface, start, **options)
    fine = rigid_icp(P, surface, coarse.transform, **options)
    return replace(fine, init=coarse.init, time_s=coarse.time_s + fine.time_s)


_POOLS: dict = {}
# a forked child (a study's process pool, a crash test) inherits the executors but not their
# threads: a job submitted there would never run, so the child starts with none
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_POOLS.clear)


def _pool(name: str):
    """One extra thread per role for overlap=True: ``basin`` runs the basin check beside the
    next stage, ``restart`` one of its restarts beside the other. The compiled closest-point
    kernels release the GIL, so they run side by side."""
    if name not in _POOLS:
        from concurrent.futures import ThreadPoolExecutor

        _POOLS[name] = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"kneenav-{name}")
    return _POOLS[name]


def _next(P, surface, rigid, M, options) -> Stage:
    """The stage after rigid, done or refused (with the reason)."""
    try:
        return Stage(M.name, "done", next_stage(P, surface, rigid, M, **options))
    except KneenavError as exc:
        return Stage(M.name, "refused", None, str(exc))


def run_method(
    points,
    atlas,
    *,
    landmarks: FemurLandmarks | None = None,
    init=None,
    start_source: str | None = None,
    labels="infer",
    model="affine",
    policy: QualityPolicy = DEFAULT_POLICY,
    basin: BasinSearch | None = DEFAULT_BASIN_SEARCH,
    overlap: bool = False,
    **options,
) -> MethodResult:
    """Register digitized ``points`` (N x 3, mm, patient frame) to ``atlas`` by the method.

    Start: the initial alignment from the patient's ``landmarks`` (same frame as the
    points; a patient of the other side is mirrored), or ``init`` (4 x 4, patient ->
    atlas; ``start_source`` "given" or "warm"), or neither (identity: the verdict rejects
    it). ``labels``: the region of each point (the layout checks), or ``"infer"`` (the
    default): each point takes the atlas region nearest to where the registration puts it
    (:func:`kneenav.anatomy.regions.nearest_regions`), so a partial digitization without
    labels is still rejected for its missing regions; an atlas without landmarks has no
    regions, and then ``"infer"`` skips the layout checks, as ``labels=None`` does on
    purpose. ``model``: the
    stage after rigid ("affine", the method; "rigid" to stop after the first; or any
    :class:`~kneenav.registration.RegistrationModel`). ``basin``: the restart search
    (:mod:`kneenav.method.basin`; needs atlas landmarks; None to skip). ``overlap``: run the
    basin check in a second thread while the next stage starts from the rigid minimum (kept
    when the check keeps that minimum, redone from the new one when it switches): the same
    result, less wall time where a core is free (navigation); a study running one process
    per core gains nothing from it. ``options`` go to every ICP stage (see
    :func:`kneenav.registration.rigid_icp`).

    Raises :class:`KneenavError` for user mistakes (bad points, start, units, options);
    a stage that refuses its own outcome is recorded, and the verdict rejects.
    """
    surface, atlas_lm, atlas_name = _atlas_parts(atlas)
    M = get_model(model)
    P = as_points(points, name="digitized points", min_count=3)
    _check_arguments(landmarks, policy, basin, options)
    infer = isinstance(labels, str)
    if infer and labels != "infer":
        raise KneenavError(f"labels must be one label per point or 'infer', got {labels!r}")
    if not infer and labels is not None and len(labels) != len(P):
        raise KneenavError(f"{len(labels)} region labels for {len(P)} points")
    if infer and atlas_lm is None:
        infer, labels = False, None  # no regions to infer: no layout checks
    mirrored = False
    if landmarks is not None:
        if init is not None:
            raise KneenavError("give either patient landmarks or a start pose, not both")
        if atlas_lm is None:
            raise KneenavError("the atlas has no landmarks: a landmark start needs them")
        start = np.asarray(initial_alignment(landmarks, atlas_lm), dtype=float)
        source = "landmarks"
        mirrored = landmarks.side != atlas_lm.side
    elif init is not None:
        start = as_transform(init, name="start pose")
        source = start_source or "given"
    else:
        start = np.eye(4)
        source = "none"
    if source not in START_SOURCES:
        raise KneenavError(f"start_source must be one of {START_SOURCES}, got {source!r}")

    rigid = rigid_stage(P, surface, start, **options)
    report = None
    check = basin is not None and atlas_lm is not None
    ahead = None  # (rigid it started from, its stage): the next stage run beside the check
    if check and overlap and M.name != "rigid":
        pending = _pool("basin").submit(check_basin, P, surface, rigid, atlas_lm, basin,
                                        pool=_pool("restart"), **options)
        try:
            ahead = (rigid, _next(P, surface, rigid, M, options))
        finally:
            chosen, report = pending.result()
        rigid = chosen
    elif check:
        rigid, report = check_basin(P, surface, rigid, atlas_lm, basin, **options)
    stages = [Stage("rigid", "done", rigid)]
    refusal = None
    if M.name != "rigid":
        stage = ahead[1] if ahead is not None and ahead[0] is rigid else \
            _next(P, surface, rigid, M, options)
        stages.append(stage)
        refusal = stage.reason or None
    final = [s.result for s in stages if s.status == "done"][-1]
    if infer:
        labels = nearest_regions(final.apply(P), surface, atlas_lm)
    verdict = assess(final, P, surface, labels=labels, policy=policy,
                     has_start=source != "none")
    if refusal is not None:
        verdict = verdict.rejected(f"{M.name} stage refused: {refusal}")
    return MethodResult(atlas_name, start, source, mirrored, tuple(stages), verdict, report,
                        policy)
