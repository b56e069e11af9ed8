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
key); each worker process builds the exact-distance index once per mesh and caches it.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field

import numpy as np
from threadpoolctl import threadpool_limits

from ..errors import KneenavError
from ..surface import Surface
from .store import ResultStore

__all__ = ["MeshData", "run_jobs", "derive_seed", "id_key"]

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

    def surface(self) -> Surface:
        s = _SURFACES.get(self.key)
        if s is None:
            s = Surface(self.vertices, self.faces, name=self.name, check_units=False)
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
) -> list[dict]:
    """Run ``jobs`` and return all their records (also appended to ``store`` as they finish)."""
    jobs = list(jobs)
    out: list[dict] = []
    if total is None:
        total = sum(int(getattr(j, "n_records", 1)) for j in jobs)

    def collect(records, bar):
        for r in records:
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
            _run_dask(jobs, scheduler, lambda recs: collect(recs, bar))
        elif workers == 1 or len(jobs) == 1:
            for j in jobs:
                collect(j(), bar)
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


def _run_dask(jobs, scheduler, collect) -> None:
    try:
        from dask.distributed import Client, as_completed
    except ImportError as exc:  # pragma: no cover
        raise KneenavError(
            "--scheduler needs dask.distributed: pip install 'dask[distributed]'"
        ) from exc
    own = False
    if isinstance(scheduler, Client):
        client = scheduler
    elif isinstance(scheduler, str):
        client = Client(scheduler)
        own = True
    elif hasattr(scheduler, "scheduler_address"):  # a LocalCluster or similar
        client = Client(scheduler)
        own = True
    else:
        raise KneenavError(
            "scheduler must be a dask scheduler address ('tcp://host:8786'), a Client or a cluster"
        )
    futures = client.map(_call, jobs, pure=False)
    try:
        for fut in as_completed(futures):
            collect(fut.result())
    except BaseException:
        client.cancel(futures)
        raise
    finally:
        if own:
            client.close()
