"""Dask workers set up for kneenav's studies.

dask starts every worker process with ``MALLOC_TRIM_THRESHOLD_=65536`` (its
``distributed.nanny.pre-spawn-environ``: memory goes back to the system at once). Setting
that variable also fixes glibc's mmap threshold at 128 KiB, so every array above it is
mapped afresh and unmapped when freed; kneenav's jobs on whole bone meshes make many such
arrays (reading a mesh, detecting its landmarks, digitizing it). Measured on this 2-core
machine: 16 cohort jobs (each patient's landmarks, digitization and registration) 1.64 s with
the variable against 1.06 s without, 64 patient meshes read in 2.70 s against 1.38 s; the
sensitivity study's jobs (registrations of 1,000 points) only 4% (5.30 against 5.07 s).
:func:`prepare_workers` gives each worker of a client (present and future) glibc's large
thresholds back (32 MiB mmap, 64 MiB trim: the most its own dynamic setting reaches);
elsewhere (no glibc, the variable not set) it changes nothing.

The cost: a worker may hold up to 64 MiB of freed memory instead of returning it at once
(dask's memory monitor counts it as unmanaged memory), on every worker of the cluster, for
as long as the workers live (a worker plugin stays registered). On a cluster shared with
memory-bound work, set ``KNEENAV_KEEP_DASK_MALLOC=1`` in the process that runs the study:
the workers are left as dask made them.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

from distributed.diagnostics.plugin import WorkerPlugin

__all__ = ["MallocThresholds", "prepare_workers", "restore_malloc_thresholds"]

#: glibc's mallopt parameters
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
#: set (not "0") to leave dask's workers as dask made them
KEEP_ENV = "KNEENAV_KEEP_DASK_MALLOC"
MMAP_THRESHOLD = 32 * 2**20
TRIM_THRESHOLD = 64 * 2**20


def restore_malloc_thresholds() -> bool:
    """In this process, undo what ``MALLOC_TRIM_THRESHOLD_`` did to glibc's thresholds;
    True when they were changed."""
    if "MALLOC_TRIM_THRESHOLD_" not in os.environ:
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)
                and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))


class MallocThresholds(WorkerPlugin):
    """Runs :func:`restore_malloc_thresholds` on each worker as it joins."""

    name = "kneenav-malloc-thresholds"
    idempotent = True

    def setup(self, worker) -> None:
        restore_malloc_thresholds()


def prepare_workers(client) -> None:
    """Set up every worker of ``client`` (a dask Client) for kneenav's jobs (module doc)."""
    if os.environ.get(KEEP_ENV, "").strip() not in ("", "0"):
        return
    register = getattr(client, "register_plugin", None) or client.register_worker_plugin
    register(MallocThresholds())
