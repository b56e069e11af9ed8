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
from ..method.alignment import initial_alignment
from ..transforms import perturbation
from .runner import (
    MeshData,
    check_resumable,
    derive_seed,
    fingerprint,
    landmarks_hash,
    points_hash,
    registration_record,
    run_jobs,
)
from .sampling import digitize
from .stats import sensitivity_table
from .store import ResultStore, write_parquet
from .tre import TRE_FIELDS

__all__ = ["SensitivityStudy", "SensitivityJob", "sensitivity_study", "POINTS_STREAM",
           "records_frame", "flag_local_minima", "LOCAL_MINIMUM_RULE", "trial_key"]

#: spawn-key index of the per-patient point-sampling stream (trial indices are below it)
POINTS_STREAM = 2**32

#: record columns that vary run to run (timing); everything else is reproducible
NONDETERMINISTIC = ("time_s",)

#: how a trial is flagged as ending in a worse ICP local minimum (see flag_local_minima)
LOCAL_MINIMUM_FACTOR, LOCAL_MINIMUM_MARGIN_MM = 1.5, 0.1
LOCAL_MINIMUM_RULE = (
    f"final RMS > {LOCAL_MINIMUM_FACTOR:g} x the patient's median RMS + "
    f"{LOCAL_MINIMUM_MARGIN_MM:g} mm, taking the rigid stage's RMS for a refused registration"
)
ALL_TRIALS = "all trials"
WITHOUT_LOCAL_MINIMA = "excluding trials in a worse local minimum"
ACCEPTED_ONLY = "trials the verdict accepted"


def trial_key(atlas_id: str, patient_id: str, k: int) -> str:
    return f"sensitivity/{atlas_id}/{patient_id}/{int(k)}"


def flag_local_minima(trials: pd.DataFrame) -> pd.Series:
    """True for trials that ended in a worse ICP local minimum (:data:`LOCAL_MINIMUM_RULE`).

    Such trials converge to a distinct minimum (on the synthetic cohort: rotated ~33 deg
    about the transepicondylar axis, RMS 3.5-4.8 mm against 1.1-1.5 mm; plain ICP lands in
    the same minima), so they are a property of the method's regions, not noise.
    """
    rms = trials["rms_mm"].astype(float)
    if "rigid_rms_mm" in trials.columns:
        rms = rms.fillna(trials["rigid_rms_mm"].astype(float))
    med = rms.groupby(trials["patient"]).transform("median")
    return rms > LOCAL_MINIMUM_FACTOR * med + LOCAL_MINIMUM_MARGIN_MM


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
    fingerprint: str = ""

    @property
    def n_records(self) -> int:
        return len(self.trials)

    def __call__(self) -> list[dict]:
        from ..method import AtlasView, run_method

        atlas = AtlasView(self.atlas_mesh.surface(), self.atlas_landmarks, self.atlas_id)
        center = self.atlas_landmarks.knee_center
        out = []
        for k in self.trials:
            rng = np.random.default_rng(derive_seed(self.seed, self.patient_id, k))
            D = perturbation(rng, center, self.rotation_deg, self.translation_mm)
            key = trial_key(self.atlas_id, self.patient_id, k)
            m, failure = None, None
            try:
                # labels=None: every protocol region is digitized by construction
                m = run_method(self.points, atlas, init=D @ self.init, start_source="given",
                               labels=None, model=self.model, **self.options)
            except KneenavError as exc:
                failure = str(exc)  # the method refused the trial: an outcome, kept
            out.append(registration_record(
                key, "sensitivity", self.patient_id, self.atlas_id, m,
                self.patient_landmarks, self.atlas_landmarks, len(self.points),
                self.fingerprint, failure=failure, trial=int(k), perturbation=D.tolist()))
        return out



@dataclass(frozen=True, eq=False)
class SensitivityStudy:
    """Sensitivity-study results: one row per trial, SD per patient, largest SD (Table 1).

    ``trials["local_minimum"]`` flags the trials that ended in a worse ICP local minimum
    (:data:`LOCAL_MINIMUM_RULE`); ``trials["failure"]`` holds the message of a trial whose
    registration refused its result (no TRE; such trials are flagged by their rigid RMS).
    Table 1 is given over all trials (as published), without the flagged ones, and over the
    trials the method's verdict accepted.
    """

    trials: pd.DataFrame
    sd: pd.DataFrame
    table: pd.Series
    #: Table 1 over the trials *not* flagged ``local_minimum`` (see sensitivity_study)
    table_without_local_minima: pd.Series | None = None

    @property
    def n_local_minima(self) -> int:
        return int(self.trials["local_minimum"].sum())

    @property
    def n_refused(self) -> int:
        if "failure" not in self.trials.columns:
            return 0
        return int(self.trials["failure"].notna().sum())

    @property
    def n_rejected(self) -> int:
        """Trials whose result the method's verdict rejected (refused ones included)."""
        if "verdict" not in self.trials.columns:
            return self.n_refused
        return int((self.trials["verdict"] != "accepted").sum())

    def table1(self) -> pd.DataFrame:
        """Table 1 with both columns, plus the trial counts of each as the last rows."""
        t = pd.DataFrame({ALL_TRIALS: self.table})
        t[WITHOUT_LOCAL_MINIMA] = (self.table_without_local_minima
                                   if self.table_without_local_minima is not None
                                   else float("nan"))
        verdict = self.trials.get("verdict", pd.Series("accepted", index=self.trials.index))
        ok = self.trials[verdict == "accepted"]
        t[ACCEPTED_ONLY] = sensitivity_table(ok, list(self.table.index))[1] if len(ok) \
            else float("nan")
        n, m = len(self.trials), self.n_local_minima
        lm = ok["local_minimum"]
        t.loc["trials"] = [n, n - m, len(ok)]
        t.loc["trials in a worse local minimum"] = [m, 0, int(lm.sum())]
        failure = self.trials.get("failure", pd.Series(dtype=object, index=self.trials.index))
        t.loc["trials refused by the registration"] = [
            self.n_refused, int((failure.notna() & ~self.trials["local_minimum"]).sum()), 0]
        t.loc["trials rejected by the verdict"] = [
            self.n_rejected, int(((verdict != "accepted") & ~self.trials["local_minimum"]).sum()),
            0]
        t.index.name = "largest SD over patients"
        return t

    def format_table(self, float_format: str = "{:.4f}") -> str:
        """Table 1 as text, with the local-minimum count and the rule that flags them."""
        t = self.table1()
        body = t.iloc[:-4].copy()
        lines = [
            f"Table 1: largest SD over patients ({self.trials['patient'].nunique()} patients, "
            f"{len(self.trials)} trials)",
            f"{self.n_local_minima} of {len(self.trials)} trials ended in a worse ICP local "
            f"minimum; flagged when {LOCAL_MINIMUM_RULE}",
        ]
        if self.n_refused:
            lines.append(f"{self.n_refused} trials were refused by the registration (no TRE; "
                         "see the trials' 'failure' column; their rigid-stage errors are the "
                         "'rigid_*' columns)")
        lines.append(f"{self.n_rejected} of {len(self.trials)} trials were rejected by the "
                     f"method's verdict (see 'verdict_reasons'); the column '{ACCEPTED_ONLY}' "
                     "leaves them out")
        with pd.option_context("display.width", 200, "display.max_columns", 10):
            lines.append(body.to_string(float_format=float_format.format))
        return "\n".join(lines)

    def save(self, out_dir, parquet: bool | None = None) -> dict[str, Path]:
        """Write trials (CSV, and Parquet when pyarrow is installed: ``parquet=None``; see
        :func:`~kneenav.evaluation.store.write_parquet`), per-patient SD and Table 1."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths = {
            "trials_csv": out / "sensitivity_trials.csv",
            "trials_parquet": out / "sensitivity_trials.parquet",
            "sd_csv": out / "sensitivity_sd_per_patient.csv",
            "table_csv": out / "sensitivity_table1.csv",
            "table_txt": out / "sensitivity_table1.txt",
        }
        self.trials.to_csv(paths["trials_csv"], index=False)
        if write_parquet(self.trials, paths["trials_parquet"], parquet) is None:
            del paths["trials_parquet"]
        self.sd.to_csv(paths["sd_csv"])
        t = self.table1()
        t.columns = [ALL_TRIALS, f"{WITHOUT_LOCAL_MINIMA} ({LOCAL_MINIMUM_RULE})",
                     ACCEPTED_ONLY]
        t.to_csv(paths["table_csv"])
        paths["table_txt"].write_text(self.format_table() + "\n")
        return paths


def records_frame(records, drop=("perturbation", "transform", "key", "fingerprint")
                  ) -> pd.DataFrame:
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
    options = dict(registration_options)
    chunk = max(1, int(chunk_size))
    jobs = []
    for pid, p in patients.items():
        pid = str(pid)
        plm = getattr(p, "landmarks", None)
        if plm is None:
            raise KneenavError(f"patient {pid!r} has no landmarks: load or detect them first")
        P = pts.get(pid)
        given = P is not None
        if P is None:
            prng = np.random.default_rng(derive_seed(seed, pid, POINTS_STREAM))
            P = digitize(p.surface, plm, n_points, prng, all_vertices=all_vertices)
        P = np.asarray(P, float)
        fp = fingerprint(
            study="sensitivity", seed=int(seed),
            points=points_hash(P) if given else None,
            n_points=None if given or all_vertices else int(n_points),
            all_vertices=None if given else bool(all_vertices), noise_mm=0.0,
            options=options, rotation_deg=float(rotation_deg),
            translation_mm=float(translation_mm), model=model,
            atlas_mesh=mesh.key, atlas_landmarks=landmarks_hash(atlas_lm),
            patient_mesh=MeshData.from_surface(p.surface).key,
            patient_landmarks=landmarks_hash(plm),
        )
        init = initial_alignment(plm, atlas_lm)
        todo = [k for k in range(int(trials))
                if not check_resumable(store, trial_key(atlas_id, pid, k), fp)]
        for i in range(0, len(todo), chunk):
            jobs.append(SensitivityJob(
                pid, atlas_id, P, plm, mesh, atlas_lm, init, tuple(todo[i:i + chunk]),
                int(seed), float(rotation_deg), float(translation_mm), model, options, fp,
            ))
    records = run_jobs(jobs, store, workers=workers, scheduler=scheduler, progress=progress,
                       desc=f"sensitivity vs {atlas_id}")
    if store is not None:
        wanted = {trial_key(atlas_id, pid, k) for pid in patients for k in range(int(trials))}
        records = [r for r in store.records() if r["key"] in wanted]
    df = records_frame(records)
    if "failure" in df.columns:
        refused = df.groupby("patient")["failure"].apply(lambda f: f.notna().all())
        if refused.any():
            pid = refused[refused].index[0]
            msg = df.loc[df["patient"] == pid, "failure"].iloc[0]
            raise KneenavError(f"every registration of patient {pid!r} was refused: {msg}")
    # a trial whose final RMS exceeds 1.5 x its patient's median (+0.1 mm) ended in a
    # different, worse local minimum of ICP: flagged, kept in Table 1 (as published) and
    # reported next to a Table 1 without them
    df["local_minimum"] = flag_local_minima(df)
    sd, table = sensitivity_table(df)
    ok = df[~df["local_minimum"]]
    _, table_ok = sensitivity_table(ok) if len(ok) else (None, None)
    return SensitivityStudy(trials=df, sd=sd, table=table, table_without_local_minima=table_ok)
