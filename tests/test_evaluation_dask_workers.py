"""Dask workers set up for kneenav (glibc's malloc thresholds), and jobs whose input is
already on the workers (a cohort's patient meshes read there)."""

from __future__ import annotations

import ctypes.util
import os
import sys

import numpy as np
import pytest

from kneenav import KneenavError
from kneenav.evaluation.dask_workers import MallocThresholds, restore_malloc_thresholds
from kneenav.evaluation.runner import connect_scheduler, run_jobs

distributed = pytest.importorskip("dask.distributed")


def test_thresholds_change_only_where_dask_set_the_variable(monkeypatch):
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    assert restore_malloc_thresholds() is False
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "65536")
    glibc = sys.platform.startswith("linux") and ctypes.util.find_library("c") is not None
    assert restore_malloc_thresholds() is glibc


@pytest.mark.filterwarnings("ignore:Port")  # the second worker's dashboard port
def test_every_worker_of_a_client_gets_the_plugin(monkeypatch):
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        got, own = connect_scheduler(client)
        assert got is client and not own
        plugins = client.run(lambda dask_worker: list(dask_worker.plugins))
        assert all(MallocThresholds.name in names for names in plugins.values())
        client.unregister_worker_plugin(MallocThresholds.name)
        monkeypatch.setenv("KNEENAV_KEEP_DASK_MALLOC", "1")  # the opt-out
        connect_scheduler(client)
        assert not any(MallocThresholds.name in names for names in client.run(
            lambda dask_worker: list(dask_worker.plugins)).values())
        monkeypatch.delenv("KNEENAV_KEEP_DASK_MALLOC")
        connect_scheduler(client)
        cluster.scale(2)  # a worker that joins later gets it too
        client.wait_for_workers(2)
        plugins = client.run(lambda dask_worker: list(dask_worker.plugins))
        assert len(plugins) == 2
        assert all(MallocThresholds.name in names for names in plugins.values())


class _Job:
    """A job that needs its input bound on the worker."""

    n_records = 1

    def __init__(self, k, value=None):
        self.k, self.value = k, value

    def bind(self, value):
        return _Job(self.k, value)

    def __call__(self):
        if self.value is None:
            raise KneenavError("ran without its input")
        return [{"key": f"k{self.k}", "value": float(self.value.sum())}]


def test_inputs_already_on_the_workers_are_bound_there():
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        inputs = client.map(np.full, [3] * 4, range(4), pure=False)
        out = run_jobs([_Job(k) for k in range(4)], scheduler=client, progress=False,
                       inputs=inputs)
        assert sorted(r["value"] for r in out) == [0.0, 3.0, 6.0, 9.0]
    with pytest.raises(KneenavError, match="inputs need a scheduler"):
        run_jobs([_Job(0)], progress=False, inputs=[np.ones(3)])


def test_a_cohort_job_takes_only_the_mesh_it_was_made_for():
    from kneenav.atlas import data_path
    from kneenav.cohort.manifest import ManifestEntry
    from kneenav.cohort.runner import CohortJob, _read_patient

    entries = [ManifestEntry(p, data_path(f"{p}_femur_r.ply"), side="right")
               for p in ("MC22", "LHDL_CT")]  # the shipped meshes
    read = [_read_patient((e, True)) for e in entries]
    assert all(len(i) == 40 for _, i in read)  # identities (SHA-1) when asked for
    assert _read_patient((entries[0], False))[1] is None
    job = CohortJob(entries[0], read[0][0].ref(), None, (), 0)
    assert job.bind(read[0]).mesh is read[0][0]
    with pytest.raises(KneenavError, match="not the one this job was made for"):
        job.bind(read[1])


def test_a_worker_without_the_files_leaves_the_reading_here(monkeypatch, tmp_path):
    """Regression (review of the worker-side reading): a cluster whose workers do not see
    this machine's files (or another working directory) still runs the study; meshes are
    sent to the workers as absolute paths."""
    import shutil

    import pandas as pd

    import kneenav.cohort.runner as runner
    from kneenav.atlas import data_path, load_default_atlas
    from kneenav.cohort import cohort_study
    from kneenav.cohort.manifest import ManifestEntry

    shutil.copy(data_path("MC22_femur_r.ply"), tmp_path / "p1.ply")
    monkeypatch.chdir(tmp_path)
    entries = [ManifestEntry("P1", __import__("pathlib").Path("p1.ply"), side="right")]
    atlas = load_default_atlas()
    kw = dict(n_points=150, seed=2, progress=False)
    local = cohort_study(entries, atlas, workers=1, **kw)
    read, log = runner._read_patient, tmp_path / "worker_reads.txt"

    def on_a_worker_without_files(item):
        try:
            distributed.get_worker()
        except ValueError:  # here: read as before
            return read(item)
        with open(log, "a") as f:  # (the task runs a copy of this function)
            f.write(f"{item[0].mesh}\n")
        raise KneenavError(f"mesh file not found: {item[0].mesh}")

    monkeypatch.setattr(runner, "_read_patient", on_a_worker_without_files)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        dask = cohort_study(entries, atlas, scheduler=client, **kw)
    seen = log.read_text().split()
    assert seen and all(os.path.isabs(p) for p in seen)
    cols = ["patient", "atlas", "knee_ml_mm", "mech_frontal_deg", "rms_mm", "verdict"]
    pd.testing.assert_frame_equal(dask.results[cols].reset_index(drop=True),
                                  local.results[cols].reset_index(drop=True))
