"""The published 100-trial initial-pose sensitivity study.

For each patient: start from the published initial alignment (:func:`initial_alignment`);
in each trial rotate the patient by ``rotation_deg`` (15 deg) about a uniformly random
axis through the knee centre and translate it ``translation_mm`` (10 mm) along that axis
(:func:`kneenav.transforms.perturbation`), register rigid then affine
(:func:`kneenav.registration.register`) and record the TRE. The summary is the SD of each
measurement per patient; the study table is the largest SD over patients (Table 1;
published largest SD 0.46 deg). Trials that end in a worse ICP local minimum (final RMS
above 1.5 x the patient's median + 0.1 mm) are flagged ``local_minimum``; Table 1 is also
given without them.

Reproducibility: trial ``k`` of patient ``p`` draws its perturbation from
``SeedSequence(seed, spawn_key=(id_key(p), k))`` and the patient's digitized points
(sampled once, used by every trial) from ``spawn_key=(id_key(p), POINTS_STREAM)``, so any
trial can be recomputed alone, in any process, in any order, with identical results.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ..anatomy.landmarks import FemurLandmarks
from ..errors import KneenavError
from ..registration import register
from ..transforms import perturbation
from .alignment import initial_alignment
from .runner import MeshData, derive_seed, run_jobs
from .sampling import digitize
from .stats import sensitivity_table
from .store import ResultStore
from .tre import TRE_FIELDS, tre

__all__ = ["SensitivityStudy", "SensitivityJob", "sensitivity_study", "POINTS_STREAM",
           "records_frame"]

#: spawn-key index of the per-patient point-sampling stream (trial indices are below it)
POINTS_STREAM = 2**32

#: record columns that vary run to run (timing); everything else is reproducible
NONDETERMINISTIC = ("time_s",)


@dataclass(frozen=True, eq=False)
class SensitivityJob:
    """A chunk of sensitivity trials of one patient (picklable; runs anywhere)."""

    patient_id: str
    atlas_id: str
    points: np.ndarray
    patient_landmarks: FemurLandmarks
    atlas_mesh: MeshData
    atlas_landmarks: FemurLandmarks
    init: np.ndarray
    trials: tuple[int, ...]
    seed: int
    rotation_deg: float
    translation_mm: float
    model: str = "affine"
    options: dict = field(default_factory=dict)

    @property
    def n_records(self) -> int:
        return len(self.trials)

    def __call__(self) -> list[dict]:
        surface = self.atlas_mesh.surface()
        center = self.atlas_landmarks.knee_center
        out = []
        for k in self.trials:
            rng = np.random.default_rng(derive_seed(self.seed, self.patient_id, k))
            D = perturbation(rng, center, self.rotation_deg, self.translation_mm)
            res = register(self.points, surface, D @ self.init, model=self.model, **self.options)
            e = tre(self.patient_landmarks, res.transform, self.atlas_landmarks, rms=res.rms)
            rigid = res.rigid_stage
            out.append({
                "key": f"sensitivity/{self.atlas_id}/{self.patient_id}/{k}",
                "study": "sensitivity",
                "patient": self.patient_id,
                "atlas": self.atlas_id,
                "trial": int(k),
                **e.as_dict(),
                "rigid_rms_mm": float(rigid.rms) if rigid is not None else float("nan"),
                "iterations": int(res.iterations + (rigid.iterations if rigid else 0)),
                "converged": bool(res.converged and (rigid is None or rigid.converged)),
                "n_points": int(len(self.points)),
                "time_s": float(res.total_time_s),
                "perturbation": D.tolist(),
                "transform": res.transform.tolist(),
            })
        return out


@dataclass(frozen=True, eq=False)
class SensitivityStudy:
    """Sensitivity-study results: one row per trial, SD per patient, largest SD (Table 1)."""

    trials: pd.DataFrame
    sd: pd.DataFrame
    table: pd.Series
    #: Table 1 over the trials *not* flagged ``local_minimum`` (see sensitivity_study)
    table_without_local_minima: pd.Series | None = None

    def save(self, out_dir) -> dict[str, Path]:
        """Write trials (CSV + Parquet), per-patient SD and Table 1 (CSV) into ``out_dir``."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths = {
            "trials_csv": out / "sensitivity_trials.csv",
            "trials_parquet": out / "sensitivity_trials.parquet",
            "sd_csv": out / "sensitivity_sd_per_patient.csv",
            "table_csv": out / "sensitivity_table1.csv",
        }
        self.trials.to_csv(paths["trials_csv"], index=False)
        self.trials.to_parquet(paths["trials_parquet"], index=False)
        self.sd.to_csv(paths["sd_csv"])
        t = self.table.to_frame()
        if self.table_without_local_minima is not None:
            t["largest SD without local minima"] = self.table_without_local_minima
        t.to_csv(paths["table_csv"])
        return paths


def records_frame(records, drop=("perturbation", "transform", "key")) -> pd.DataFrame:
    """Records -> DataFrame sorted by (atlas, patient, trial), bulky columns dropped."""
    df = pd.DataFrame.from_records(list(records))
    if df.empty:
        return df
    df = df.drop(columns=[c for c in drop if c in df.columns])
    order = [c for c in ("atlas", "patient", "trial") if c in df.columns]
    for c in TRE_FIELDS:
        if c in df.columns:
            df[c] = df[c].astype(float)
    return df.sort_values(order, kind="stable").reset_index(drop=True)


def _patients(patient, points) -> tuple[dict, dict]:
    if isinstance(patient, Mapping):
        pts = dict(points or {})
        return dict(patient), pts
    pid = getattr(patient, "name", None) or "patient"
    return {pid: patient}, ({pid: points} if points is not None else {})


def sensitivity_study(
    patient,
    atlas,
    trials: int = 100,
    rotation_deg: float = 15.0,
    translation_mm: float = 10.0,
    *,
    seed: int = 0,
    rng: np.random.Generator | None = None,
    points=None,
    n_points: int = 1000,
    all_vertices: bool = False,
    model: str = "affine",
    store=None,
    workers: int | None = None,
    scheduler=None,
    chunk_size: int = 10,
    progress: bool = True,
    **registration_options,
) -> SensitivityStudy:
    """Run the sensitivity study of one patient or many against one atlas.

    ``patient``: an :class:`~kneenav.atlas.Atlas`-like object (``.surface``,
    ``.landmarks``, ``.name``) or a mapping ``{patient_id: that}``; ``atlas`` likewise.
    ``points``: the patient's digitized points (N x 3 mm, patient coordinates; a mapping
    by id for many patients); when omitted, ``n_points`` are sampled on the method's
    regions (``all_vertices=True``: every region vertex, as the published study did).
    ``seed`` fixes every random draw (see module doc); ``rng``, if given, only supplies
    that seed (``rng.integers(2**63)``). ``store``: a JSONL path or :class:`ResultStore`;
    trials already in it are skipped (resume). ``workers``/``scheduler``: see
    :func:`kneenav.evaluation.runner.run_jobs`. Other keyword arguments go to
    :func:`kneenav.registration.register` (e.g. ``tolerance``).
    """
    if int(trials) < 1:
        raise KneenavError("trials must be at least 1")
    if rng is not None:
        seed = int(rng.integers(2**63))
    patients, pts = _patients(patient, points)
    atlas_lm = getattr(atlas, "landmarks", None)
    if atlas_lm is None:
        raise KneenavError("the atlas has no landmarks: load or detect them first")
    atlas_id = str(getattr(atlas, "name", "atlas"))
    mesh = MeshData.from_surface(atlas.surface)
    if store is not None and not isinstance(store, ResultStore):
        store = ResultStore(store)
    jobs = []
    for pid, p in patients.items():
        pid = str(pid)
        plm = getattr(p, "landmarks", None)
        if plm is None:
            raise KneenavError(f"patient {pid!r} has no landmarks: load or detect them first")
        P = pts.get(pid)
        if P is None:
            prng = np.random.default_rng(derive_seed(seed, pid, POINTS_STREAM))
            P = digitize(p.surface, plm, n_points, prng, all_vertices=all_vertices)
        P = np.asarray(P, float)
        init = initial_alignment(plm, atlas_lm)
        todo = [k for k in range(int(trials))
                if store is None or f"sensitivity/{atlas_id}/{pid}/{k}" not in store]
        for i in range(0, len(todo), max(1, int(chunk_size))):
            jobs.append(SensitivityJob(
                pid, atlas_id, P, plm, mesh, atlas_lm, init,
                tuple(todo[i:i + chunk_size]), int(seed), float(rotation_deg),
                float(translation_mm), model, dict(registration_options),
            ))
    records = run_jobs(jobs, store, workers=workers, scheduler=scheduler, progress=progress,
                       desc=f"sensitivity vs {atlas_id}")
    if store is not None:
        wanted = {f"sensitivity/{atlas_id}/{pid}/{k}" for pid in patients
                  for k in range(int(trials))}
        records = [r for r in store.records() if r["key"] in wanted]
    df = records_frame(records)
    # a trial whose final RMS exceeds 1.5 x its patient's median (+0.1 mm) ended in a
    # different, worse local minimum of ICP: flagged, kept in Table 1 (as published)
    med = df.groupby("patient")["rms_mm"].transform("median")
    df["local_minimum"] = df["rms_mm"] > 1.5 * med + 0.1
    sd, table = sensitivity_table(df)
    ok = df[~df["local_minimum"]]
    _, table_ok = sensitivity_table(ok) if len(ok) else (None, None)
    return SensitivityStudy(trials=df, sd=sd, table=table, table_without_local_minima=table_ok)
