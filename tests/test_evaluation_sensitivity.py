"""Sensitivity study: identity (100 trials), resume after interruption, dask == local."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from kneenav.atlas import Atlas, load_default_atlas
from kneenav.errors import KneenavError
from kneenav.evaluation import (
    TRE_FIELDS,
    ResultStore,
    derive_seed,
    digitize,
    sensitivity_study,
)
from kneenav.evaluation.sensitivity import (
    ACCEPTED_ONLY,
    ALL_TRIALS,
    LOCAL_MINIMUM_RULE,
    WITHOUT_LOCAL_MINIMA,
    SensitivityStudy,
)
from kneenav.transforms import compose, rotation_about_axis


@pytest.fixture(scope="module")
def atlas(femur_dir):
    if not (femur_dir / "LHDL_CT_femur_r.ply").exists():
        pytest.skip(f"shared femurs not available in {femur_dir}")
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
    with pytest.warns(RuntimeWarning, match="incomplete last line"):  # said, not silent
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


def test_resume_refuses_another_configuration(atlas, patients, tmp_path):
    kw = dict(trials=2, n_points=150, seed=5, workers=1, progress=False)
    store = tmp_path / "r.jsonl"
    first = sensitivity_study(patients, atlas, store=store, **kw)
    recs = ResultStore(store).records()
    assert len({r["fingerprint"] for r in recs}) == 2  # one configuration per patient
    for change in (dict(seed=6), dict(n_points=160), dict(all_vertices=True),
                   dict(tolerance=1e-4), dict(rotation_deg=10.0), dict(translation_mm=5.0),
                   dict(model="rigid")):
        with pytest.raises(KneenavError, match="another configuration.*new --out"):
            sensitivity_study(patients, atlas, store=store, **{**kw, **change})
    moved = Atlas(atlas.surface.transformed(np.diag([1.01, 1.0, 1.0, 1.0])),
                  atlas.landmarks, atlas.name)  # same atlas name, another mesh
    with pytest.raises(KneenavError, match="another configuration"):
        sensitivity_study(patients, moved, store=store, **kw)
    p0 = patients["p0"]
    shifted = {**patients, "p0": Atlas(p0.surface, p0.landmarks.transformed(
        compose(rotation_about_axis([0, 0, 1], 1.0, p0.landmarks.knee_center))), "p0")}
    with pytest.raises(KneenavError, match="another configuration"):
        sensitivity_study(shifted, atlas, store=store, **kw)  # same patient, other landmarks
    # identical settings: nothing recomputed, identical results; more trials extend
    again = sensitivity_study(patients, atlas, store=store, **kw)
    pd.testing.assert_frame_equal(again.trials, first.trials)
    more = sensitivity_study(patients, atlas, store=store, **{**kw, "trials": 3})
    assert len(more.trials) == 6


def _fake_study() -> SensitivityStudy:
    rows = []
    for pid in ("a", "b"):
        for k in range(6):
            bad = pid == "b" and k == 5
            rows.append({"patient": pid, "trial": k, "rms_mm": 4.0 if bad else 1.0 + 0.01 * k,
                         "rigid_rms_mm": 4.5 if bad else 1.1, "failure": None,
                         **{f: (30.0 if bad else 0.1 * k) for f in TRE_FIELDS}})
    rows[4].update(rms_mm=float("nan"), rigid_rms_mm=4.4, failure="affine ICP degenerated",
                   **dict.fromkeys(TRE_FIELDS, float("nan")))
    df = pd.DataFrame(rows)
    from kneenav.evaluation.sensitivity import flag_local_minima
    from kneenav.evaluation.stats import sensitivity_table

    df["local_minimum"] = flag_local_minima(df)
    sd, table = sensitivity_table(df)
    _, ok = sensitivity_table(df[~df["local_minimum"]])
    return SensitivityStudy(df, sd, table, ok)


def test_table1_shows_both_columns_with_count_and_rule(tmp_path):
    s = _fake_study()
    # the refused trial is flagged by its rigid RMS, the other by its final RMS
    assert s.trials["local_minimum"].tolist() == [False] * 4 + [True] + [False] * 6 + [True]
    assert s.n_local_minima == 2 and s.n_refused == 1
    paths = s.save(tmp_path)
    t = pd.read_csv(paths["table_csv"], index_col=0)
    assert t.columns[0] == ALL_TRIALS
    assert t.columns[1].startswith(WITHOUT_LOCAL_MINIMA) and LOCAL_MINIMUM_RULE in t.columns[1]
    assert t.columns[2] == ACCEPTED_ONLY
    assert t.loc["trials"].tolist() == [12, 10, 12]  # the fake trials carry no verdict
    assert t.loc["trials in a worse local minimum"].tolist() == [2, 0, 2]
    assert t.loc["mech_frontal_deg", ALL_TRIALS] > 10 > t.loc["mech_frontal_deg"].iloc[1]
    text = s.format_table()
    assert "2 of 12 trials ended in a worse ICP local minimum" in text
    assert LOCAL_MINIMUM_RULE in text and ALL_TRIALS in text and WITHOUT_LOCAL_MINIMA in text
    assert "1 trials were refused" in text
    assert paths["table_txt"].read_text().strip() == text


def test_refused_registration_is_a_recorded_trial(atlas, patients, monkeypatch):
    """A trial whose affine stage refuses its fit is an outcome of the method (issue 8.8): kept
    with its reason, NaN in the Table 1 fields, its rigid stage's errors in rigid_* columns."""
    import kneenav.method.pipeline as pipeline

    real = pipeline.next_stage
    calls = {"n": 0}

    def flaky(*a, **kw):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KneenavError("affine ICP degenerated: test")
        return real(*a, **kw)

    monkeypatch.setattr(pipeline, "next_stage", flaky)
    r = sensitivity_study({"p0": patients["p0"]}, atlas, trials=3, n_points=150, seed=5,
                          workers=1, progress=False)
    row = r.trials.iloc[1]
    assert row["failure"] == "affine stage refused: affine ICP degenerated: test"
    assert row["verdict"] == "rejected" and "affine stage refused" in row["verdict_reasons"]
    assert np.isnan(row["mech_frontal_deg"]) and np.isfinite(row["rigid_rms_mm"])
    assert np.isfinite(row["rigid_mech_frontal_deg"])  # the rigid stage's own TRE, kept apart
    assert r.n_refused == 1 and r.trials["failure"].isna().sum() == 2
    assert r.n_rejected >= 1 and "rejected by the method's verdict" in r.format_table()
    # every trial refused: the settings are wrong, not the trials
    def refuse(*a, **k):
        raise KneenavError("points in metres")

    monkeypatch.setattr(pipeline, "rigid_icp", refuse)
    with pytest.raises(KneenavError, match="every registration of patient 'p0'.*metres"):
        sensitivity_study({"p0": patients["p0"]}, atlas, trials=2, n_points=150, seed=5,
                          workers=1, progress=False)


def test_table1_has_a_column_over_the_accepted_trials_only():
    """Regression (review 3): Table 1's SDs mixed rejected trials in, with no column without."""
    s = _fake_study()
    trials = s.trials.copy()
    trials["verdict"] = "accepted"
    trials.loc[trials["local_minimum"], "verdict"] = "rejected"
    t = SensitivityStudy(trials, s.sd, s.table, s.table_without_local_minima).table1()
    assert t.loc["trials", ACCEPTED_ONLY] == 10
    assert t.loc["trials rejected by the verdict"].tolist()[0] == 2
    np.testing.assert_allclose(t[ACCEPTED_ONLY].iloc[:-4].astype(float),
                               t[WITHOUT_LOCAL_MINIMA].iloc[:-4].astype(float))
