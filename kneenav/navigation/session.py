"""An intraoperative digitization session: landmarks, surface points, hip centre, registration.

Every coordinate a session takes or returns is in the **femur reference marker's frame**
(mm): stylus tips as the tracker reports them relative to the reference. The registration
maps that frame into the atlas (``RegistrationResult.transform``: patient -> atlas), so
anything defined on the atlas reaches the patient through its inverse.

With a ``path`` the session is written (atomically, JSON) after every change and
:meth:`NavigationSession.open` restores it exactly after a crash.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..anatomy.landmarks import POINT_FIELDS, FemurLandmarks
from ..anatomy.regions import REGIONS as ANATOMY_REGIONS
from ..atlas import Atlas
from ..errors import KneenavError
from ..io import read_json, write_json_atomic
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
SESSION_FORMAT_VERSION = 1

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
        self.revision = 0
        self.events: list[str] = []
        if self.path is not None:
            if self.path.exists() and not overwrite:
                raise KneenavError(
                    f"session file {self.path} already exists: reopen it with "
                    "NavigationSession.open (kneenav serve --session FILE) or choose a new file"
                )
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

    def _run(self, P, labels, **start):
        return run_method(P, self.atlas, labels=labels, model=self.model, policy=self.policy,
                          **start, **self.registration_options)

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
    def to_dict(self) -> dict:
        from .. import __version__

        return {
            "format": SESSION_FORMAT,
            "format_version": SESSION_FORMAT_VERSION,
            "kneenav_version": __version__,
            "atlas": {
                "name": self.source_atlas.name,
                "fingerprint": atlas_fingerprint(self.source_atlas),
            },
            "side": self.side,
            "model": self.model,
            "registration_options": self.registration_options,
            "revision": self.revision,
            "landmarks": {k: v.tolist() for k, v in self.landmarks.items()},
            # one string of exact float reprs per region: compact, lossless, fast to write
            "regions": {
                k: {"n": len(v), "xyz": " ".join(map(repr, v.ravel().tolist()))}
                for k, v in self.regions.items()
            },
            "pivot": None if self.pivot is None else self.pivot.to_dict(),
            "registration": None if self.registration is None else self.registration.to_dict(),
            "registration_info": dict(self.registration_info),
            "events": list(self.events[-200:]),
        }

    def save(self, path=None) -> Path:
        """Write the session now (atomic replace); ``path`` also becomes the session file."""
        if path is not None:
            self.path = Path(path)
        if self.path is None:
            raise KneenavError("this session has no file: give save() a path")
        write_json_atomic(self.path, self.to_dict())
        return self.path

    def _changed(self, event: str) -> None:
        self.revision += 1
        self.events.append(event)
        if self.path is not None:
            write_json_atomic(self.path, self.to_dict())

    @classmethod
    def open(cls, path, atlas: Atlas | None = None) -> NavigationSession:
        """Reopen a session file (e.g. after a crash) exactly as it was last written.

        ``atlas`` defaults to the embedded default atlas; it must be the atlas the session
        was recorded with (checked by a hash of the mesh).
        """
        p = Path(path)
        d = read_json(p)
        if not isinstance(d, dict) or d.get("format") != SESSION_FORMAT:
            raise KneenavError(f"{p} is not a kneenav navigation session file")
        if int(d.get("format_version", 0)) > SESSION_FORMAT_VERSION:
            raise KneenavError(
                f"{p} was written by kneenav {d.get('kneenav_version')} in a newer session "
                "format; upgrade kneenav to open it"
            )
        if atlas is None:
            from ..atlas import load_default_atlas

            atlas = load_default_atlas()
        rec = d.get("atlas", {})
        if rec.get("fingerprint") != atlas_fingerprint(atlas):
            raise KneenavError(
                f"{p} was recorded against atlas {rec.get('name')!r}, not {atlas.name!r} (mesh "
                "hash differs); reopen it with the same atlas mesh (--atlas MESH)"
            )
        try:
            s = cls(
                atlas,
                d["side"],
                None,
                model=d.get("model", "affine"),
                registration_options=d.get("registration_options") or {},
            )
            s.landmarks = {k: np.asarray(v, dtype=float) for k, v in d["landmarks"].items()}
            s.regions = {k: _read_region(k, v) for k, v in d["regions"].items()}
            s.pivot = PivotResult.from_dict(d["pivot"]) if d.get("pivot") else None
            s.registration = (
                RegistrationResult.from_dict(d["registration"]) if d.get("registration") else None
            )
            s.registration_info = dict(d.get("registration_info") or {})
            s.revision = int(d["revision"])
            s.events = list(d.get("events", []))
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, KneenavError):
                raise
            raise KneenavError(f"{p} is a damaged session file: {exc!r}") from None
        s.path = p
        return s

    def status(self) -> str:
        regs = ", ".join(f"{r} {len(v)}" for r, v in self.regions.items()) or "none"
        lms = ", ".join(self.landmarks) or "none"
        reg = "none" if self.registration is None else f"RMS {self.registration.rms:.2f} mm"
        return f"landmarks: {lms}; points: {regs}; registration: {reg}"


def _read_region(name: str, rec) -> np.ndarray:
    if isinstance(rec, dict):
        P = np.array(rec["xyz"].split(), dtype=float).reshape(-1, 3)
        if len(P) != int(rec["n"]):
            raise KneenavError(f"stored region {name} holds {len(P)} points, not {rec['n']}")
        return as_points(P, name=f"stored region {name}")
    return as_points(rec, name=f"stored region {name}")
