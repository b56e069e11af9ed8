"""An intraoperative digitization session: landmarks, surface points, hip centre, registration.

Every coordinate a session takes or returns is in the **femur reference marker's frame**
(mm): stylus tips as the tracker reports them relative to the reference. The registration
maps that frame into the atlas (``RegistrationResult.transform``: patient -> atlas), so
anything defined on the atlas reaches the patient through its inverse.

With a ``path`` every change is on disk when the call returns (an fsync'd line of an
append-only journal, :mod:`kneenav.navigation.journal`; inside :meth:`NavigationSession.batch`
one fsync when the batch ends), and :meth:`NavigationSession.open` restores the last
completed change exactly after a crash. One process at a time holds a session file.
"""

from __future__ import annotations

import contextlib
import hashlib
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..anatomy.landmarks import POINT_FIELDS, FemurLandmarks
from ..anatomy.regions import REGIONS as ANATOMY_REGIONS
from ..atlas import Atlas
from ..errors import KneenavError
from ..method import (
    DEFAULT_POLICY,
    PROTOCOL_REGIONS,
    QualityPolicy,
    RegionQuality,
    assess,
    digitized_landmarks,
    initial_alignment,
    run_method,
)
from ..method import Verdict as QualityReport
from ..registration import RegistrationResult
from ..transforms import apply, as_point, as_points
from .journal import COMPACT_BYTES, MAX_EVENTS, Journal, points_record, record_points, replay
from .pivot import PivotResult, pivot_calibration
from .plan import SurgicalPlan, default_plan, transfer_plan

__all__ = [
    "NavigationSession",
    "QualityReport",
    "RegionQuality",
    "VerifyResult",
    "REGIONS",
    "REQUIRED_REGIONS",
    "DIGITIZED_LANDMARKS",
    "SESSION_FORMAT",
    "MAX_ACCEPT_RMS_MM",
    "INLIER_DISTANCE_MM",
    "MIN_INLIER_FRACTION",
    "MIN_REGION_POINTS",
    "MIN_REGISTRATION_POINTS",
    "MIN_REGIONS",
    "MIN_PLANARITY",
    "SCALE_RANGE",
]

SESSION_FORMAT = "kneenav-navigation-session"
SESSION_FORMAT_VERSION = 2

#: digitization regions a session accepts: every :mod:`kneenav.anatomy.regions` name (the
#: published ALL_REGIONS plus the distal condyle faces)
REGIONS = ANATOMY_REGIONS
#: regions the protocol digitizes: a registration missing any of them is rejected
REQUIRED_REGIONS = PROTOCOL_REGIONS
#: landmarks digitized with the stylus for the initial alignment (the hip centre comes
#: from pivoting, or may be given with add_landmark("hip_center", ...))
DIGITIZED_LANDMARKS = tuple(
    n for n in POINT_FIELDS if n not in ("hip_center", "anatomic_axis_point")
)
LANDMARK_NAMES = DIGITIZED_LANDMARKS + ("hip_center",)

# ------------------------------------- quality thresholds: the method's default policy
MAX_ACCEPT_RMS_MM = DEFAULT_POLICY.max_rms_mm
INLIER_DISTANCE_MM = DEFAULT_POLICY.inlier_distance_mm
MIN_INLIER_FRACTION = DEFAULT_POLICY.min_inlier_fraction
MIN_REGION_POINTS = DEFAULT_POLICY.min_region_points
MIN_REGISTRATION_POINTS = DEFAULT_POLICY.min_points
MIN_REGIONS = DEFAULT_POLICY.min_regions
MIN_PLANARITY = DEFAULT_POLICY.min_planarity
SCALE_RANGE = DEFAULT_POLICY.scale_range


def atlas_fingerprint(atlas: Atlas) -> str:
    """Short hash of the atlas mesh, so a session is never reopened against another atlas."""
    h = hashlib.sha1()
    h.update(np.ascontiguousarray(atlas.surface.vertices, dtype=float).tobytes())
    h.update(np.ascontiguousarray(atlas.surface.faces, dtype=np.int64).tobytes())
    return h.hexdigest()[:16]


@dataclass(frozen=True)
class VerifyResult:
    """Where a stylus touch falls relative to the registered atlas (patient frame, mm)."""

    point: np.ndarray
    signed_distance_mm: float  #: + outside the bone, - inside (patient mm)
    surface_point: np.ndarray  #: closest atlas-surface point, in the patient frame
    nearest_landmark: str
    landmark_distance_mm: float

    def summary(self) -> str:
        where = "outside" if self.signed_distance_mm >= 0 else "inside"
        return (
            f"{abs(self.signed_distance_mm):.2f} mm {where} the bone surface; nearest landmark "
            f"{self.nearest_landmark} at {self.landmark_distance_mm:.1f} mm"
        )


class NavigationSession:
    """One patient's intraoperative registration to an atlas (reference-marker frame, mm).

    ``NavigationSession(atlas, side, path=None)``; ``model`` is "affine" (rigid, then affine:
    the method) or "rigid"; ``registration_options`` go to every ICP stage; ``policy`` judges
    every registration (:class:`kneenav.method.QualityPolicy`). Transforms refer to the
    atlas as given (a left patient on a right atlas is mirrored onto it, never the atlas).
    """

    def __init__(
        self,
        atlas: Atlas,
        side: str,
        path=None,
        *,
        model: str = "affine",
        registration_options: dict | None = None,
        overwrite: bool = False,
        policy: QualityPolicy = DEFAULT_POLICY,
    ) -> None:
        if not isinstance(atlas, Atlas):
            raise KneenavError(f"expected a kneenav Atlas, got {type(atlas).__name__}")
        if side not in ("left", "right"):
            raise KneenavError(f"side must be 'left' or 'right', got {side!r}")
        if model not in ("rigid", "affine"):
            raise KneenavError(f"model must be 'rigid' or 'affine', got {model!r}")
        self.source_atlas = atlas
        self.atlas = atlas  # never mirrored: the method mirrors a patient of the other side
        self.policy = policy
        self.side = side
        self.model = model
        self.registration_options = dict(registration_options or {})
        self.path = None if path is None else Path(path)
        self.landmarks: dict[str, np.ndarray] = {}
        self.regions: dict[str, np.ndarray] = {}
        self.pivot: PivotResult | None = None
        self.registration: RegistrationResult | None = None
        self.registration_info: dict = {}
        self.method_result = None  #: the last kneenav.method.MethodResult (not persisted)
        self.revision = 0
        self.events: list[str] = []
        self._journal: Journal | None = None
        self._saved: tuple[dict, dict] | None = None  # (fields, regions) as last written
        self._batch_depth = 0
        if self.path is not None:
            journal = Journal(self.path)
            if journal.exists() and not overwrite:
                journal.close()
                raise KneenavError(
                    f"session file {self.path} already exists: reopen it with "
                    "NavigationSession.open (kneenav serve --session FILE) or choose a new file"
                )
            journal.activate()
            self._journal = journal
            self._changed("created")

    # ------------------------------------------------------------------ digitization
    def add_landmark(self, name: str, point) -> None:
        """Record a digitized landmark (reference frame, mm); re-digitizing replaces it."""
        if name not in LANDMARK_NAMES:
            raise KneenavError(
                f"unknown landmark {name!r}; digitize one of {', '.join(LANDMARK_NAMES)}"
            )
        self.landmarks[name] = as_point(point, name=f"landmark {name}")
        self._changed(f"landmark {name}")

    def add_points(self, region: str, points) -> int:
        """Append streamed surface points (N x 3, mm) to a digitization region; returns the
        region's new count. Rejects the whole batch if any point is NaN/inf."""
        if region not in REGIONS:
            raise KneenavError(f"unknown region {region!r}; regions are {', '.join(REGIONS)}")
        P = as_points(points, name=f"points for region {region}")
        old = self.regions.get(region)
        self.regions[region] = P.copy() if old is None else np.vstack([old, P])
        self._changed(f"points {region} +{len(P)}")
        return len(self.regions[region])

    def clear_region(self, region: str) -> None:
        if region not in self.regions:
            raise KneenavError(f"region {region!r} holds no points")
        del self.regions[region]
        self._changed(f"clear {region}")

    def reset(self) -> None:
        """Forget every landmark, point, hip centre and registration (the file is kept)."""
        self.landmarks.clear()
        self.regions.clear()
        self.pivot = None
        self.registration = None
        self.method_result = None
        self.registration_info = {}
        self._changed("reset")

    def points(self) -> np.ndarray:
        """All digitized surface points, region by region in REGIONS order (N x 3)."""
        parts = [self.regions[r] for r in REGIONS if r in self.regions]
        return np.vstack(parts) if parts else np.empty((0, 3))

    @property
    def n_points(self) -> int:
        return int(sum(len(v) for v in self.regions.values()))

    # ------------------------------------------------------------------ hip centre
    def hip_center_from_pivoting(self, femur_poses, **limits) -> PivotResult:
        """Kinematic hip centre from femur-marker poses (marker -> camera) recorded while the
        leg is circumducted; stored as the ``hip_center`` landmark (reference frame)."""
        res = pivot_calibration(femur_poses, **limits)
        self.pivot = res
        self.landmarks["hip_center"] = res.hip_center.copy()
        self._changed(f"pivot rms {res.rms_mm:.2f} mm")
        return res

    # ------------------------------------------------------------------ alignment
    def patient_landmarks(self) -> FemurLandmarks:
        """The digitized landmarks as FemurLandmarks (reference frame); see
        :func:`kneenav.method.digitized_landmarks` (side checked against the geometry)."""
        return digitized_landmarks(self.landmarks, self.side, self.atlas.require_landmarks())

    def initial_alignment(self) -> np.ndarray:
        """Landmark-based start pose (patient -> atlas, the published protocol): knee centres
        coincide, mechanical and AP axes align, AP/ML scaled by the distal dimension ratios;
        a patient of the other side than the atlas is mirrored onto it."""
        patient = self.patient_landmarks()
        return np.asarray(initial_alignment(patient, self.atlas.require_landmarks()), float)

    # ------------------------------------------------------------------ registration
    def register(self) -> RegistrationResult:
        """The method (:func:`kneenav.method.run_method`) on all points. Warm-starts from the
        previous accepted registration; otherwise (or if the warm start is rejected) starts
        from the digitized landmarks' initial alignment."""
        n = self.n_points
        if n < self.policy.min_points:
            raise KneenavError(
                f"registration needs at least {self.policy.min_points} surface points, the "
                f"session has {n}; digitize the regions {', '.join(REQUIRED_REGIONS)}"
            )
        P, labels = self.points(), self._labels()
        prev_ok = self.registration is not None and self.registration_info.get("accepted", False)
        m = None
        if prev_ok:
            m = self._run(P, labels, init=self.registration.transform, start_source="warm")
            if not m.accepted:
                m = None
        if m is None:
            m = self._run(P, labels, landmarks=self.patient_landmarks())
        self.method_result = m
        self.registration = m.registration
        self.registration_info = {
            "start": m.start_source, "n_points": n, "accepted": m.accepted,
            "data": self._data_hash(), "stages": {s.name: s.status for s in m.stages},
            "mirrored": m.mirrored,
        }
        self._quality = (self._data_hash(), m.verdict)
        self._changed(f"register rms {m.registration.rms:.3f} mm ({m.start_source}, "
                      f"{m.verdict.status})")
        return m.registration

    def warm_up(self) -> float:
        """Run the method once on points of the atlas itself, recording nothing, so that the
        operation's first registration does not also load the compiled kernels and build the
        atlas's closest-point structures (``kneenav serve`` does this before it listens: a
        fresh server's first registration measured 363 ms, the next ones 23 ms). Returns
        the seconds it took."""
        t = time.perf_counter()
        rng = np.random.default_rng(0)
        # off the surface as a stylus's points are: closest points on edges and vertices
        # (libigl's tie settling, built on first use) and every stage run as in the OR
        P = self.atlas.surface.sample(1000, rng) + rng.normal(0.0, 0.5, (1000, 3))
        try:
            self._run(P, "infer", landmarks=self.atlas.require_landmarks())
        except KneenavError:
            pass  # only warming: a refused registration of these points changes nothing
        return time.perf_counter() - t

    def _run(self, P, labels, **start):
        # overlap: the basin check beside the affine stage (same result, less latency)
        return run_method(P, self.atlas, labels=labels, model=self.model, policy=self.policy,
                          overlap=True, **start, **self.registration_options)

    def _labels(self) -> np.ndarray:
        return np.concatenate([[r] * len(self.regions[r]) for r in REGIONS if r in self.regions])

    def _data_hash(self) -> str:
        """Hash of everything a registration depends on: points (region by region) and
        landmarks. Re-digitizing a region with as many points changes it."""
        h = hashlib.sha1()
        for r in REGIONS:
            if r in self.regions:
                h.update(r.encode())
                h.update(np.ascontiguousarray(self.regions[r], dtype=float).tobytes())
        for k in sorted(self.landmarks):
            h.update(k.encode())
            h.update(np.ascontiguousarray(self.landmarks[k], dtype=float).tobytes())
        return h.hexdigest()

    def atlas_to_patient(self) -> np.ndarray:
        """4 x 4 shipped atlas -> reference-frame transform (the inverse of the registration;
        for a patient of the other side it includes the mirroring, det < 0)."""
        return self._require_registration().inverse()

    def _require_registration(self) -> RegistrationResult:
        """The current registration, refused unless :meth:`quality` accepts it: a rejected
        or stale registration must never guide a cut or a verification touch."""
        if self.registration is None:
            raise KneenavError("not registered yet: digitize the regions and register first")
        q = self.quality()
        if not q.accepted:
            raise KneenavError(
                "the current registration is not accepted (" + "; ".join(q.reasons) + "): "
                "fix that and register again before using it"
            )
        return self.registration

    # ------------------------------------------------------------------ quality
    def quality(self) -> QualityReport:
        """Accept/reject the current registration by the session's policy; a registration
        made before the points or landmarks last changed is stale, hence rejected."""
        if self.registration is None:
            return QualityReport(
                accepted=False,
                reasons=("not registered",),
                warnings=(),
                rms_mm=float("nan"),
                inlier_fraction=0.0,
                n_points=self.n_points,
                converged=False,
                scales=(),
                missing_regions=tuple(r for r in REQUIRED_REGIONS if r not in self.regions),
            )
        data = self._data_hash()
        cached = getattr(self, "_quality", None)
        if cached is not None and cached[0] == data:
            q = cached[1]
        else:
            q = assess(self.registration, self.points(), self.atlas.surface,
                       labels=self._labels() if self.regions else None, policy=self.policy,
                       has_start=self.registration_info.get("start", "given") != "none")
            stages = self.registration_info.get("stages", {})
            refused = [k for k, v in stages.items() if v == "refused"]
            if refused:
                q = q.rejected(f"{', '.join(refused)} stage refused")
            if not self.registration_info.get("accepted", True) and q.accepted:
                q = q.rejected("rejected when it was made")
        if self.registration_info.get("data", data) != data:
            q = q.rejected("points or landmarks changed since the registration: register again")
        if self.pivot is not None and self.pivot.rms_mm > 5.0:
            q = replace(q, warnings=q.warnings
                        + (f"pivoting residual {self.pivot.rms_mm:.1f} mm is high",))
        return q

    # ------------------------------------------------------------------ verification
    def verify(self, point) -> VerifyResult:
        """Signed distance of a stylus touch from the registered atlas surface and the
        nearest atlas landmark, all in the patient (reference) frame, mm."""
        res = self._require_registration()
        p = as_point(point, name="verification point")
        pa = res.apply(p[None])
        S = self.atlas.surface
        c = S.closest(pa).points
        sign = 1.0 if S.signed_distance(pa)[0] >= 0 else -1.0
        Tinv = res.inverse()
        cp = apply(Tinv, c)[0]
        dist = sign * float(np.linalg.norm(p - cp))
        lm = self.atlas.require_landmarks()
        names = [n for n in POINT_FIELDS if n != "anatomic_axis_point"]
        L = apply(Tinv, np.array([getattr(lm, n) for n in names]))
        dl = np.linalg.norm(L - p, axis=1)
        i = int(np.argmin(dl))
        return VerifyResult(p, dist, cp, names[i], float(dl[i]))

    # ------------------------------------------------------------------ plan transfer
    def default_plan(self, depth_mm: float | None = None) -> SurgicalPlan:
        """The atlas's standard plan (distal resection plane, axes), atlas frame."""
        return default_plan(self.atlas) if depth_mm is None else default_plan(self.atlas, depth_mm)

    def transfer(self, plan: SurgicalPlan | None = None) -> SurgicalPlan:
        """Carry an atlas plan (default: :meth:`default_plan`) into the reference frame."""
        plan = self.default_plan() if plan is None else plan
        return transfer_plan(plan, self.atlas_to_patient())

    # ------------------------------------------------------------------ persistence
    def _fields(self) -> dict:
        """Everything persisted except the surface points, the revision and the events."""
        from .. import __version__

        fp = getattr(self, "_atlas_fp", None)
        if fp is None:
            fp = self._atlas_fp = atlas_fingerprint(self.source_atlas)
        return {
            "format": SESSION_FORMAT,
            "format_version": SESSION_FORMAT_VERSION,
            "kneenav_version": __version__,
            "atlas": {"name": self.source_atlas.name, "fingerprint": fp},
            "side": self.side,
            "model": self.model,
            "registration_options": self.registration_options,
            "landmarks": {k: v.tolist() for k, v in self.landmarks.items()},
            "pivot": None if self.pivot is None else self.pivot.to_dict(),
            "registration": None if self.registration is None else self.registration.to_dict(),
            "registration_info": dict(self.registration_info),
        }

    def to_dict(self) -> dict:
        d = self._fields()
        d["revision"] = self.revision
        d["regions"] = {k: points_record(v) for k, v in self.regions.items()}
        d["events"] = list(self.events[-MAX_EVENTS:])
        return d

    def save(self, path=None) -> Path:
        """Write the whole session now as one snapshot (and empty its journal); ``path``
        also becomes the session file (locked; the old one is released)."""
        if path is not None and (self.path is None or Path(path) != self.path):
            journal = Journal(path)
            journal.activate()
            old, self._journal, self.path = self._journal, journal, Path(path)
            if old is not None:
                old.close()
        if self.path is None:
            raise KneenavError("this session has no file: give save() a path")
        self._compact()
        return self.path

    @contextlib.contextmanager
    def batch(self):
        """Group changes (a burst of points): one fsync when the outermost batch ends, so
        acknowledge them only after the ``with`` block."""
        self._batch_depth += 1
        try:
            yield self
        finally:
            self._batch_depth -= 1
            if self._batch_depth == 0:
                self.commit()

    def commit(self) -> None:
        """Make every change so far durable (done by each change outside :meth:`batch`)."""
        if self._journal is not None:
            try:
                self._journal.sync()
            except BaseException:
                self._saved = None  # the next change rewrites the whole file
                raise

    def commit_started(self):
        """Start making every change so far durable while the caller goes on (e.g. computes a
        registration); returns ``wait()``: call it before acknowledging anything, it returns
        once those changes are on disk or raises what the fsync raised."""
        if self._journal is None:
            return lambda: None
        pending = self._journal.sync_started()

        def wait() -> None:
            try:
                pending()
            except BaseException:
                self._saved = None  # the next change rewrites the whole file
                raise

        return wait

    def close(self) -> None:
        """Release the session file (every change is already on disk); changes after this
        raise until the session is reopened."""
        if self._journal is not None:
            try:
                self.commit()
            finally:
                self._journal.close()
                self._journal = None

    def __enter__(self) -> NavigationSession:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _compact(self) -> None:
        fields = self._fields()
        d = dict(fields, revision=self.revision,
                 regions={k: points_record(v) for k, v in self.regions.items()},
                 events=list(self.events[-MAX_EVENTS:]))
        try:
            self._journal.compact(d)
        except BaseException:
            self._saved = None
            raise
        self._saved = (fields, dict(self.regions))

    def _changed(self, event: str) -> None:
        self.revision += 1
        self.events.append(event)
        if len(self.events) > 2 * MAX_EVENTS:
            del self.events[:-MAX_EVENTS]
        if self.path is None:
            return
        if self._journal is None:
            raise KneenavError(f"session file {self.path} was closed: this change is not "
                               "saved; reopen the session with NavigationSession.open")
        j = self._journal
        try:
            if self._saved is None or j.journal_bytes > COMPACT_BYTES:
                self._compact()
                return
            j.append(self._change_record(event))
            if self._batch_depth == 0:
                j.sync()
        except BaseException:
            self._saved = None  # a failed or partial line: the next change compacts
            raise

    def _change_record(self, event: str) -> dict:
        """One journal line: the fields that changed since the last line, new points."""
        fields, regions = self._fields(), self.regions
        old_fields, old_regions = self._saved
        rec: dict = {"revision": self.revision, "event": event}
        changed = {k: v for k, v in fields.items() if k not in old_fields or old_fields[k] != v}
        if changed:
            rec["set"] = changed
        whole = {name: None for name in old_regions if name not in regions}
        tails = {}
        for name, P in regions.items():
            O = old_regions.get(name)
            if O is P:
                continue
            if O is not None and len(P) > len(O) and np.array_equal(P[: len(O)], O):
                tails[name] = points_record(P[len(O):])
            elif O is None or not np.array_equal(P, O):
                whole[name] = points_record(P)
        if whole:
            rec["regions"] = whole
        if tails:
            rec["append"] = tails
        self._saved = (fields, dict(regions))
        return rec

    @classmethod
    def open(cls, path, atlas: Atlas | None = None) -> NavigationSession:
        """Reopen a session file (e.g. after a crash) at its last completed change, and
        hold it (another process opening it is refused until :meth:`close` or exit).

        ``atlas`` defaults to the embedded default atlas; it must be the atlas the session
        was recorded with (checked by a hash of the mesh).
        """
        p = Path(path)
        try:
            found = p.exists() or p.with_name(p.name + ".journal").exists()
        except OSError as exc:
            raise KneenavError(f"cannot read session file {p}: {exc.strerror}") from None
        if not found:
            raise KneenavError(f"file not found: {p}")
        journal = Journal(p)
        try:
            snap, records = journal.read()
            if not isinstance(snap, dict) or snap.get("format") != SESSION_FORMAT:
                raise KneenavError(f"{p} is not a kneenav navigation session file")
            _check_version(p, snap)
            d = replay(snap, records, str(p))
            s = cls._restore(p, d, atlas)
            journal.activate()
            s.path, s._journal = p, journal
            s._compact()
        except BaseException:
            journal.close()
            raise
        return s

    @classmethod
    def _restore(cls, p: Path, d: dict, atlas: Atlas | None) -> NavigationSession:
        """A session (without its file) from a session dict, every field checked."""
        _check_version(p, d)
        if atlas is None:
            from ..atlas import load_default_atlas

            atlas = load_default_atlas()
        rec = d.get("atlas")
        if not isinstance(rec, dict):
            raise KneenavError(f"{p} is a damaged session file: 'atlas' is not an object")
        if rec.get("fingerprint") != atlas_fingerprint(atlas):
            raise KneenavError(
                f"{p} was recorded against atlas {rec.get('name')!r}, not {atlas.name!r} (mesh "
                "hash differs); reopen it with the same atlas mesh (--atlas MESH)"
            )
        try:
            for key, kind in (("landmarks", dict), ("regions", dict), ("events", list),
                              ("registration_options", (dict, type(None))),
                              ("registration_info", (dict, type(None)))):
                if not isinstance(d.get(key), kind):
                    raise KneenavError(f"{key!r} is {type(d.get(key)).__name__}, not "
                                       f"{'a list' if kind is list else 'an object'}")
            if not _is_int(d.get("revision")) or d["revision"] < 0:
                raise KneenavError(f"revision {d.get('revision')!r} is not a count")
            s = cls(atlas, d.get("side"), None, model=d.get("model", "affine"),
                    registration_options=d.get("registration_options") or {})
            for name, v in d["landmarks"].items():
                if name not in LANDMARK_NAMES:
                    raise KneenavError(f"unknown landmark {name!r} (kneenav records "
                                       f"{', '.join(LANDMARK_NAMES)})")
                s.landmarks[name] = as_point(v, name=f"stored landmark {name}")
            for name, v in d["regions"].items():
                if name not in REGIONS:
                    raise KneenavError(f"unknown region {name!r} (regions are "
                                       f"{', '.join(REGIONS)})")
                s.regions[name] = _read_region(name, v)
            s.pivot = PivotResult.from_dict(d["pivot"]) if d.get("pivot") else None
            s.registration = (
                RegistrationResult.from_dict(d["registration"]) if d.get("registration") else None
            )
            info = dict(d.get("registration_info") or {})
            for key in ("n_points", "revision"):
                if key in info and not _is_int(info[key]):
                    raise KneenavError(f"registration_info {key} {info[key]!r} is not a count")
            s.registration_info = info
            s.revision = d["revision"]
            s.events = [str(e) for e in d["events"]]
        except KneenavError as exc:
            raise KneenavError(f"{p} is a damaged session file: {exc}") from None
        except (KeyError, TypeError, ValueError, AttributeError, OverflowError,
                IndexError) as exc:
            raise KneenavError(f"{p} is a damaged session file: {exc!r}") from None
        return s

    def status(self) -> str:
        regs = ", ".join(f"{r} {len(v)}" for r, v in self.regions.items()) or "none"
        lms = ", ".join(self.landmarks) or "none"
        reg = "none" if self.registration is None else f"RMS {self.registration.rms:.2f} mm"
        return f"landmarks: {lms}; points: {regs}; registration: {reg}"


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check_version(p: Path, d: dict) -> None:
    v = d.get("format_version")
    if not _is_int(v) or v < 1:
        raise KneenavError(
            f"{p} is a damaged session file: format_version {v!r} is not a positive integer"
        )
    if v > SESSION_FORMAT_VERSION:
        raise KneenavError(
            f"{p} was written by kneenav {d.get('kneenav_version')} in a newer session "
            "format; upgrade kneenav to open it"
        )


def _read_region(name: str, rec) -> np.ndarray:
    if not isinstance(rec, dict):
        return as_points(rec, name=f"stored region {name}")
    return as_points(record_points(rec, f"stored region {name}"), name=f"stored region {name}")

