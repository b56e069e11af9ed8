"""Run study jobs in-process, on local cores or on a dask.distributed cluster.

A *job* is a picklable callable returning a list of result records (dicts with a unique
``key``). :func:`run_jobs` runs jobs and hands every record to a :class:`ResultStore` the
moment its job completes, with a tqdm progress bar counting records. Executors:

* ``workers=1``: in this process (no pickling), for tests and debugging;
* ``workers=None`` or ``n > 1`` (default): a local ``ProcessPoolExecutor`` with
  ``os.cpu_count()`` (or n) processes;
* ``scheduler="tcp://host:8786"`` (or a ``dask.distributed.Client``/``LocalCluster``):
  the same jobs submitted to a dask.distributed cluster.

Ctrl-C cancels the jobs not yet started and re-raises ``KeyboardInterrupt``; finished
records are already in the store, so a re-run continues where it stopped.

Meshes travel to workers as :class:`MeshData` (vertex and face arrays with a content
key); each worker process builds the exact-distance index once per mesh and caches it. On a
dask cluster a job's *shared* meshes (the atlas: the same in every job) go to every worker
once (``client.scatter(..., broadcast=True)``), and each job carries only their keys
(:meth:`MeshData.ref`): a job opts in with ``shared_meshes()`` and ``without_shared()``.

Every record carries a configuration ``fingerprint`` (:func:`fingerprint`: a short hash of
everything that determines its numbers: seed, points, noise, registration options,
perturbation, model, atlas mesh and landmarks, patient mesh and landmarks, and the kneenav
version, registration defaults and code fingerprint (:mod:`.provenance`), which every record
also stores in plain text);
:func:`check_resumable` refuses to reuse a stored record whose key matches but whose
fingerprint does not. :func:`registration_record` is the one builder of result records.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field

import numpy as np
from threadpoolctl import threadpool_limits

from ..errors import KneenavError
from ..surface import Surface
from .provenance import provenance, registration_defaults
from .store import ResultStore
from .tre import TRE_FIELDS

__all__ = [
    "MeshData",
    "run_jobs",
    "derive_seed",
    "id_key",
    "fingerprint",
    "landmarks_hash",
    "check_resumable",
    "registration_record",
    "check_scheduler_address",
    "connect_scheduler",
    "provenance",
    "registration_defaults",
]

_SURFACES: dict[str, Surface] = {}


@dataclass(frozen=True, eq=False)
class MeshData:
    """A mesh as plain arrays (mm) that pickles cheaply; ``surface()`` is cached per process."""

    vertices: np.ndarray
    faces: np.ndarray
    name: str = "surface"
    key: str = field(default="")

    @classmethod
    def from_surface(cls, surface: Surface) -> MeshData:
        h = hashlib.sha1()
        h.update(np.ascontiguousarray(surface.vertices).tobytes())
        h.update(np.ascontiguousarray(surface.faces).tobytes())
        return cls(surface.vertices, surface.faces, surface.name, h.hexdigest())

    def ref(self) -> MeshData:
        """This mesh without its arrays: its key only, for a process that has the mesh
        already (see :func:`run_jobs` with a scheduler)."""
        return MeshData(np.empty((0, 3)), np.empty((0, 3), np.int64), self.name, self.key)

    @property
    def is_ref(self) -> bool:
        return len(self.vertices) == 0

    def surface(self, cache: bool = True) -> Surface:
        """The Surface (cached per process by ``key`` unless ``cache=False``)."""
        s = _SURFACES.get(self.key)
        if s is None and self.is_ref:
            raise KneenavError(
                f"mesh {self.name!r} ({self.key[:12]}) was sent to the workers once and is not "
                "in this process: run the job through run_jobs, which installs it first")
        if s is None:
            s = Surface(self.vertices, self.faces, name=self.name, check_units=False)
            if not cache:
                return s
            if len(_SURFACES) > 32:
                _SURFACES.clear()
            _SURFACES[self.key] = s
        return s


def id_key(identifier: str) -> int:
    """A stable 63-bit integer for a patient/atlas id (SHA-256 of its UTF-8 text)."""
    return int.from_bytes(hashlib.sha256(str(identifier).encode()).digest()[:8], "big") >> 1


def derive_seed(seed: int, *parts) -> np.random.SeedSequence:
    """Deterministic SeedSequence from a study seed and ids/indices (strings are hashed)."""
    key = tuple(id_key(p) if isinstance(p, str) else int(p) for p in parts)
    return np.random.SeedSequence(int(seed), spawn_key=key)


def landmarks_hash(landmarks) -> str:
    """SHA-1 of a :class:`FemurLandmarks`' side, points and dimensions (not ``info``)."""
    d = landmarks.to_dict()
    d.pop("info", None)
    return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()


def points_hash(points) -> str:
    """SHA-1 of an N x 3 point array (float64 bytes)."""
    return hashlib.sha1(np.ascontiguousarray(points, dtype=float).tobytes()).hexdigest()


def fingerprint(**parts) -> str:
    """A short (16 hex digit) hash of a study configuration given as JSON-able keywords,
    together with :func:`provenance` (kneenav version, registration defaults, code
    fingerprint), so records of another kneenav, other defaults or other code are never
    resumed as if they were this run's.

    Floats hash by their exact value; keyword order does not matter.
    """
    parts = {**parts, "_provenance": provenance()}
    text = json.dumps(parts, sort_keys=True, separators=(",", ":"), default=repr)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def check_resumable(store: ResultStore | None, key: str, fp: str) -> bool:
    """True when ``store`` already holds ``key`` computed with configuration ``fp``.

    A stored record with that key but another fingerprint raises :class:`KneenavError`:
    the folder holds results of another configuration and must not be mixed with these.
    """
    if store is None or key not in store:
        return False
    rec = store.get(key)
    old = rec.get("fingerprint")
    if old != fp:
        now = provenance()
        why = ("seed, cohort size, points, noise, registration options, perturbation, model, "
               "atlas or patient")
        if rec.get("kneenav_version", "unknown") != now["kneenav_version"]:
            why = (f"they were written by kneenav {rec.get('kneenav_version', 'unknown (older)')}"
                   f", this is kneenav {now['kneenav_version']}; the numbers may differ")
        elif rec.get("registration_defaults", now["registration_defaults"]) != now[
                "registration_defaults"]:
            why = (f"they were computed with other registration defaults "
                   f"({rec['registration_defaults']}; now {now['registration_defaults']})")
        elif rec.get("kneenav_code") != now["kneenav_code"]:
            why = ("they were written by other kneenav code (code fingerprint "
                   f"{rec.get('kneenav_code', 'not recorded: older')}, now "
                   f"{now['kneenav_code']}: the package changed since); the numbers may differ")
        raise KneenavError(
            f"{store.path} holds results of another configuration for {key!r} "
            f"(fingerprint {old or 'missing'}, this run {fp}): {why}; refusing to mix them "
            "(nothing was re-run): use a new --out (a new store) or re-run with the same "
            "settings and kneenav"
        )
    return True


def registration_record(key: str, study: str, patient: str, atlas: str, method,
                        patient_landmarks, atlas_landmarks, n_points: int, fp: str, *,
                        failure: str | None = None, **extra) -> dict:
    """The result record of one run of the method: the one builder every study uses.

    ``method``: the :class:`~kneenav.method.MethodResult` (None when the method raised;
    ``failure`` = its message). The Table 1 fields are the errors of the *method's*
    registration (the affine stage): when that stage was refused they are NaN, never the
    rigid stage's; the rigid stage's own errors are kept as ``rigid_<field>`` columns, and
    ``failure`` holds the refusal. ``verdict`` / ``verdict_reasons`` are the policy's
    judgement; ``iterations`` / ``time_s`` are all stages' totals (basin check included) and
    ``converged`` is True only when every stage converged. ``extra`` fields (trial, side,
    perturbation, ...) are stored as well.
    """
    nan = float("nan")
    vals = {**dict.fromkeys(TRE_FIELDS, nan), "rms_mm": nan, "knee_pd_mm": nan,
            **{f"rigid_{f}": nan for f in TRE_FIELDS}, "rigid_rms_mm": nan,
            "iterations": 0, "converged": False, "time_s": nan, "verdict": "rejected",
            "verdict_reasons": failure, "basin_switched": None, "transform": None}
    if method is not None:
        from .tre import tre

        rigid = method.rigid
        er = tre(patient_landmarks, rigid.transform, atlas_landmarks, rms=rigid.rms)
        vals.update({f"rigid_{f}": getattr(er, f) for f in TRE_FIELDS})
        vals["rigid_rms_mm"] = float(rigid.rms)
        done = [s.result for s in method.stages if s.result is not None]
        vals["iterations"] = int(sum(r.iterations for r in done))
        vals["converged"] = bool(all(r.converged for r in done))
        vals["time_s"] = float(method.total_time_s)
        vals["verdict"] = method.verdict.status
        vals["verdict_reasons"] = "; ".join(method.verdict.reasons) or None
        vals["basin_switched"] = None if method.basin is None else bool(method.basin.switched)
        last = method.stages[-1]
        if last.status == "done":
            e = tre(patient_landmarks, last.result.transform, atlas_landmarks,
                    rms=last.result.rms)
            vals.update(e.as_dict())
            vals["transform"] = last.result.transform.tolist()
        else:
            failure = f"{last.name} stage {last.status}: {last.reason}"
    transform = vals.pop("transform")
    return {"key": key, "study": study, "patient": patient, "atlas": atlas, **extra, **vals,
            "failure": failure, "n_points": int(n_points), "fingerprint": fp,
            "transform": transform}


def _call(job):
    # one registration per core: nested BLAS threads in every worker oversubscribe the
    # cores and halve the throughput (measured: 92 -> 41 ms per registration on 2 cores)
    with threadpool_limits(1):
        return job()


def _progress(total: int, desc: str, enabled: bool):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="reg", disable=not enabled, dynamic_ncols=True)


def run_jobs(
    jobs: Sequence[Callable[[], list[dict]]],
    store: ResultStore | None = None,
    *,
    workers: int | None = None,
    scheduler=None,
    progress: bool = True,
    desc: str = "registrations",
    total: int | None = None,
    inputs: Sequence | None = None,
) -> list[dict]:
    """Run ``jobs`` and return all their records (also appended to ``store`` as they finish).

    ``inputs`` (with a ``scheduler`` that is a dask Client: the futures must be its own):
    per job, a future already on the workers (e.g. the patient's mesh read there) or None;
    the worker runs ``job.bind(value)`` instead, so the data never travels through this
    process. Each is let go once its job is submitted."""
    jobs = list(jobs)
    if inputs is not None:
        inputs = list(inputs)
        if scheduler is None or len(inputs) != len(jobs):
            raise KneenavError("inputs need a scheduler and one input (or None) per job")
    out: list[dict] = []
    if total is None:
        total = sum(int(getattr(j, "n_records", 1)) for j in jobs)

    stamp = provenance()

    def collect(records, bar):
        for r in records:
            for k, v in stamp.items():
                r.setdefault(k, v)
            if store is not None:
                store.append(r)
            out.append(r)
        bar.update(len(records))

    if workers is not None and int(workers) < 1:
        raise KneenavError("workers must be at least 1")
    with _progress(total, desc, progress) as bar:
        if not jobs:
            return out
        if scheduler is not None:
            _run_dask(jobs, scheduler, lambda recs: collect(recs, bar), inputs)
        elif workers == 1 or len(jobs) == 1:
            for j in jobs:
                collect(_call(j), bar)
        else:
            n = min(int(workers or os.cpu_count() or 1), len(jobs))
            pool = ProcessPoolExecutor(max_workers=n)
            try:
                pending = {pool.submit(_call, j) for j in jobs}
                while pending:
                    done, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for f in done:
                        collect(f.result(), bar)
            except BaseException:
                pool.shutdown(wait=False, cancel_futures=True)
                raise
            pool.shutdown(wait=True)
    return out


#: dask.distributed address forms: ``tcp://host:port`` (also tls, ws, wss, ucx)
_ADDRESS = re.compile(r"^(tcp|tls|ws|wss|ucx)://(\[[0-9a-fA-F:]+\]|[A-Za-z0-9_.-]+):(\d{1,5})$")
#: seconds to wait for a scheduler before giving up
CONNECT_TIMEOUT_S = 5.0


def check_scheduler_address(address: str) -> str:
    """``address`` if it is a dask scheduler address ``tcp://host:port``, else KneenavError."""
    if not isinstance(address, str):
        raise KneenavError(f"a scheduler address is text like 'tcp://host:8786', got "
                           f"{type(address).__name__}")
    m = _ADDRESS.match(address.strip())
    if m is None or not 0 < int(m.group(3)) < 65536:
        raise KneenavError(
            f"scheduler address {address!r} is not of the form tcp://HOST:PORT (e.g. "
            "tcp://10.0.0.5:8786, as printed by `dask scheduler`)")
    return address.strip()


def connect_scheduler(scheduler, timeout_s: float = CONNECT_TIMEOUT_S):
    """A ``dask.distributed.Client`` for an address, Client or cluster; ``(client, own)``.

    ``own`` is True when the client was made here (the caller closes it). An address that
    is malformed or does not answer within ``timeout_s`` raises KneenavError.
    """
    try:
        from dask.distributed import Client
    except ImportError as exc:  # pragma: no cover
        raise KneenavError(
            "--scheduler needs dask.distributed: pip install 'dask[distributed]'"
        ) from exc
    from .dask_workers import prepare_workers

    if isinstance(scheduler, Client):
        prepare_workers(scheduler)
        return scheduler, False
    if isinstance(scheduler, str):
        address = check_scheduler_address(scheduler)
        try:
            client = Client(address, timeout=f"{float(timeout_s)}s")
        except (OSError, TimeoutError) as exc:
            raise KneenavError(
                f"no dask scheduler answered at {address} within {float(timeout_s):g} s "
                f"({type(exc).__name__}); start one (`dask scheduler`) or check the address"
            ) from None
        except Exception as exc:  # something answered, but not a dask scheduler
            raise KneenavError(
                f"{address} did not answer as a dask scheduler ({type(exc).__name__}: "
                f"{str(exc)[:100]}); check the address and port") from None
        return _prepared(client), True
    if hasattr(scheduler, "scheduler_address"):  # a LocalCluster or similar
        return _prepared(Client(scheduler)), True
    raise KneenavError(
        "scheduler must be a dask scheduler address ('tcp://host:8786'), a Client or a cluster"
    )


def _prepared(client):
    """``client`` with its workers set up (:func:`prepare_workers`), closed if that fails."""
    from .dask_workers import prepare_workers

    try:
        prepare_workers(client)
    except BaseException:
        client.close()
        raise
    return client


def _call_shared(job, meshes, bound=None):
    """A job whose shared meshes arrived once per worker: install them, then run it (given
    its input, ``bound``, when it has one: see :func:`run_jobs`)."""
    for m in meshes:
        m.surface()  # cached in this worker by key: the job's refs find it
    return _call(job if bound is None else job.bind(bound))


def _shared(jobs) -> dict:
    """key -> MeshData of every job's shared meshes (the atlas), in first-seen order."""
    out: dict = {}
    for j in jobs:
        for m in getattr(j, "shared_meshes", tuple)():
            out.setdefault(m.key, m)
    return out


def _run_dask(jobs, scheduler, collect, inputs=None) -> None:
    from dask.distributed import as_completed

    client, own = connect_scheduler(scheduler)
    try:
        shared = _shared(jobs)
        # the atlas goes to every worker once, not inside every job's task
        sent = dict(zip(shared, client.scatter(list(shared.values()), broadcast=True,
                                               hash=False), strict=True)) if shared else {}
        futures = []
        for i, j in enumerate(jobs):
            meshes = []
            if hasattr(j, "shared_meshes"):
                meshes = [sent[m.key] for m in j.shared_meshes()]
                j = j.without_shared()
            bound = None
            if inputs is not None:
                bound, inputs[i] = inputs[i], None  # the task holds it from now on
            futures.append(client.submit(_call_shared, j, meshes, bound, pure=False))
        try:
            for fut in as_completed(futures):
                collect(fut.result())
        except BaseException:
            client.cancel(futures)
            raise
    finally:
        if own:
            client.close()
