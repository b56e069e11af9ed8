"""Sensitivity study: identity (100 trials), resume after interruption, dask == local."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from kneenav.atlas import Atlas, load_default_atlas
from kneenav.evaluation import (
    TRE_FIELDS,
    ResultStore,
    derive_seed,
    digitize,
    sensitivity_study,
)
from kneenav.transforms import compose, rotation_about_axis

FEMURS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "femurs"
pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")


@pytest.fixture(scope="module")
def atlas():
    p = FEMURS / "LHDL_CT_femur_r.ply"
    if not p.exists():
        pytest.skip("shared femurs not available")
    a = load_default_atlas()
    a.require_landmarks()
    return a


@pytest.fixture(scope="module")
def patients(atlas):
    """Two affine-ish patients derived from the atlas (cheap, deterministic)."""
    out = {}
    L = atlas.landmarks
    for i, (sc, ang) in enumerate([(1.05, 25.0), (0.94, -40.0)]):
        T = compose(rotation_about_axis([0.2, 0.4, 1.0], ang, L.knee_center),
                    np.diag([sc, 1.0 / sc, sc, 1.0]))
        T[:3, 3] = [3.0 * i, -5.0, 12.0]
        out[f"p{i}"] = Atlas(atlas.surface.transformed(T), L.transformed(T), f"p{i}")
    return out


def _det(df: pd.DataFrame) -> pd.DataFrame:
    return df.drop(columns=["time_s"])


def test_identity_100_trials(atlas):
    """Patient = atlas, 100 perturbed starts: every TRE field < 0.05 mm / deg."""
    r = sensitivity_study(atlas, atlas, trials=100, n_points=300, seed=11, workers=1,
                          progress=False)
    assert len(r.trials) == 100
    assert r.trials["trial"].tolist() == list(range(100))
    worst = r.trials[list(TRE_FIELDS)].abs().max()
    assert (worst < 0.05).all(), worst
    assert r.trials["converged"].all()
    assert list(r.table.index) == list(TRE_FIELDS)
    assert (r.table < 0.05).all()


def test_per_trial_rng_is_deterministic():
    a = np.random.default_rng(derive_seed(3, "patient 7", 5)).random(4)
    b = np.random.default_rng(derive_seed(3, "patient 7", 5)).random(4)
    c = np.random.default_rng(derive_seed(3, "patient 7", 6)).random(4)
    d = np.random.default_rng(derive_seed(3, "patient 8", 5)).random(4)
    assert np.array_equal(a, b) and not np.array_equal(a, c) and not np.array_equal(a, d)


def test_resume_after_interruption_is_identical(atlas, patients, tmp_path):
    kw = dict(trials=6, n_points=200, seed=5, workers=1, progress=False, chunk_size=2)
    full = sensitivity_study(patients, atlas, store=tmp_path / "full.jsonl", **kw)
    assert len(full.trials) == 12
    # an interrupted run: 5 complete records and half of the 6th on disk
    lines = (tmp_path / "full.jsonl").read_bytes().splitlines(keepends=True)
    (tmp_path / "cut.jsonl").write_bytes(b"".join(lines[:5]) + lines[5][: len(lines[5]) // 2])
    store = ResultStore(tmp_path / "cut.jsonl")
    assert len(store) == 5  # the torn line is dropped ...
    assert (tmp_path / "cut.jsonl").read_bytes().endswith(b"\n")  # ... and truncated away
    resumed = sensitivity_study(patients, atlas, store=store, **kw)
    pd.testing.assert_frame_equal(_det(resumed.trials), _det(full.trials))
    pd.testing.assert_series_equal(resumed.table, full.table)
    # the 5 finished records were not recomputed: their timing is the original one
    orig = ResultStore(tmp_path / "full.jsonl").records()[:5]
    again = {r["key"]: r for r in ResultStore(tmp_path / "cut.jsonl").records()}
    assert all(again[r["key"]]["time_s"] == r["time_s"] for r in orig)
    assert len(ResultStore(tmp_path / "cut.jsonl")) == 12
    # without a store: same numbers
    plain = sensitivity_study(patients, atlas, **kw)
    pd.testing.assert_frame_equal(_det(plain.trials), _det(full.trials))


def test_dask_and_process_pool_equal_local(atlas, patients):
    distributed = pytest.importorskip("dask.distributed")
    pts = {
        pid: digitize(p.surface, p.landmarks, 200, np.random.default_rng(1))
        for pid, p in patients.items()
    }
    kw = dict(trials=4, points=pts, seed=9, progress=False, chunk_size=2)
    local = sensitivity_study(patients, atlas, workers=1, **kw)
    pool = sensitivity_study(patients, atlas, workers=2, **kw)
    with distributed.LocalCluster(processes=False, n_workers=1, threads_per_worker=2,
                                  dashboard_address=None) as cluster:
        with distributed.Client(cluster) as client:
            dask = sensitivity_study(patients, atlas, scheduler=client, **kw)
    pd.testing.assert_frame_equal(_det(pool.trials), _det(local.trials))
    pd.testing.assert_frame_equal(_det(dask.trials), _det(local.trials))
