"""Cohort and patient-as-atlas studies (the published Figure 2 / t- and F-test analyses).

Cohort study: for every manifest patient, load or detect its landmarks, digitize the
method's regions (``n_points`` samples, or every region vertex with ``all_vertices=True``
as the published study did), start from the published initial alignment, register rigid
then affine to the atlas and compute the TRE. One record per (atlas, patient), persisted
as it completes (JSONL store; re-runs skip finished patients). The patient's points are
drawn from ``SeedSequence(seed, (id_key(patient), POINTS_STREAM))``, the same points
whichever atlas they are registered to.

Patient as atlas: patient k (its mesh and landmarks) becomes the atlas; every other
patient is registered to it and to the default atlas; per measurement a two-sample t-test
compares the means (significance 0.01) and an F-test the variances (significance 0.02).

Against each atlas, the patients that are that atlas's own bone (its mesh, or a synthetic
deformation of the real femur it was made from: :func:`kneenav.cohort.bases.
atlas_bone_patients`) are left out and listed in ``excluded``: registering a bone to a
deformation of itself measures nothing about other bones (knee AP error ~0.01 mm against
~3 mm for the others).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd

from ..anatomy.landmarks import FemurLandmarks
from ..atlas import Atlas
from ..errors import KneenavError
from ..evaluation import (
    F_TEST_ALPHA,
    T_TEST_ALPHA,
    TRE_FIELDS,
    MeshData,
    ResultStore,
    compare_atlases,
    derive_seed,
    digitize,
    records_frame,
    run_jobs,
    summary_table,
)
from ..evaluation.runner import (
    check_resumable,
    connect_scheduler,
    fingerprint,
    landmarks_hash,
    registration_record,
)
from ..evaluation.sensitivity import POINTS_STREAM
from ..evaluation.store import write_parquet
from ..method import AtlasView, run_method
from ..surface import Surface
from .bases import atlas_bone_patients, exclusion_note, mesh_identity
from .manifest import ManifestEntry

__all__ = ["AtlasData", "CohortJob", "CohortStudy", "PatientAtlasStudy", "cohort_study",
           "patient_as_atlas_study", "load_entry"]


def _landmarks_file(entry: ManifestEntry) -> FemurLandmarks | None:
    if entry.landmarks is None:
        return None
    from ..anatomy.files import read_landmarks

    lm = read_landmarks(entry.landmarks)
    if entry.side is not None and lm.side != entry.side:
        raise KneenavError(
            f"patient {entry.id}: landmark file says {lm.side}, manifest says {entry.side}")
    return lm


def load_entry(entry: ManifestEntry) -> tuple[Surface, FemurLandmarks]:
    """A manifest patient's surface and landmarks (read if listed, else detected)."""
    surface = Surface.load(entry.mesh, name=entry.id)
    lm = _landmarks_file(entry)
    if lm is None:
        from ..anatomy import detect_landmarks

        lm = detect_landmarks(surface, side=entry.side)
    return surface, lm


@dataclass(frozen=True)
class AtlasData:
    """One atlas as a job needs it: id, mesh, landmarks, and the record fingerprint."""

    id: str
    mesh: MeshData
    landmarks: FemurLandmarks
    fingerprint: str


@dataclass(frozen=True, eq=False)
class CohortJob:
    """Register one manifest patient to one or more atlases (picklable; runs anywhere).

    The patient's landmarks (``landmarks``; detected here, once, when None) and digitized
    points are the same for every atlas.
    """

    entry: ManifestEntry
    mesh: MeshData
    landmarks: FemurLandmarks | None
    atlases: tuple[AtlasData, ...]
    seed: int
    n_points: int = 1000
    all_vertices: bool = False
    noise_mm: float = 0.0
    model: str = "affine"
    options: dict = field(default_factory=dict)

    @property
    def n_records(self) -> int:
        return len(self.atlases)

    def shared_meshes(self) -> tuple[MeshData, ...]:
        """The atlas meshes, the same in every job: sent once per dask worker."""
        return tuple(a.mesh for a in self.atlases)

    def without_shared(self) -> CohortJob:
        """This job with its atlas meshes replaced by their keys (:meth:`MeshData.ref`)."""
        return replace(self, atlases=tuple(replace(a, mesh=a.mesh.ref()) for a in self.atlases))

    def bind(self, read: tuple[MeshData, str | None]) -> CohortJob:
        """This job with its patient's mesh as read on the worker (see :func:`run_jobs`)."""
        if read[0].key != self.mesh.key:
            raise KneenavError(f"patient {self.entry.id}: the mesh read on the worker is not "
                               "the one this job was made for")
        return replace(self, mesh=read[0])

    def __call__(self) -> list[dict]:
        surface = self.mesh.surface(cache=False)
        lm = self.landmarks
        if lm is None:
            from ..anatomy import detect_landmarks

            lm = detect_landmarks(surface, side=self.entry.side)
        rng = np.random.default_rng(derive_seed(self.seed, self.entry.id, POINTS_STREAM))
        P = digitize(surface, lm, self.n_points, rng, noise_mm=self.noise_mm,
                     all_vertices=self.all_vertices)
        out = []
        for a in self.atlases:
            m, failure = None, None
            try:
                # labels=None: the study digitizes every protocol region by construction, so
                # the layout checks (and region inference) would judge nothing
                m = run_method(P, AtlasView(a.mesh.surface(), a.landmarks, a.id),
                               landmarks=lm, labels=None, model=self.model, **self.options)
            except KneenavError as exc:
                failure = f"patient {self.entry.id}: {exc}"  # recorded; the study goes on
            out.append(registration_record(
                f"cohort/{a.id}/{self.entry.id}", "cohort", self.entry.id, a.id, m, lm,
                a.landmarks, len(P), a.fingerprint, failure=failure, side=lm.side))
        return out



@dataclass(frozen=True, eq=False)
class CohortStudy:
    """Per-patient TRE records against one or more atlases, and their summary."""

    results: pd.DataFrame
    summary: pd.DataFrame
    #: per atlas id: the patients left out as that atlas's own bone (see module doc)
    excluded: dict = field(default_factory=dict)

    def exclusion_notes(self) -> list[str]:
        """One line per atlas: how many patients were excluded against it and why."""
        return [exclusion_note(a, ids) for a, ids in self.excluded.items()]

    def rejected(self) -> dict[str, list[tuple[str, str]]]:
        """Per atlas: (patient, reasons) of the registrations the verdict did not accept."""
        out: dict[str, list[tuple[str, str]]] = {}
        if self.results.empty or "verdict" not in self.results.columns:
            return out
        bad = self.results[self.results["verdict"] != "accepted"]
        for _, r in bad.iterrows():
            why = r.get("verdict_reasons")
            out.setdefault(str(r["atlas"]), []).append(
                (str(r["patient"]), str(why) if isinstance(why, str) else "rejected"))
        return out

    def summary_blocks(self) -> dict[str, pd.DataFrame]:
        """Per atlas, over the registrations the verdict accepted: rows = measurements,
        columns = mean, SD, min, max, n (:attr:`summary` keeps every registration, the
        published protocol, which had no verdict)."""
        out = {}
        if self.results.empty:
            return out
        for aid, g in self.results.groupby("atlas", sort=False):
            if "verdict" in g.columns:
                g = g[g["verdict"] == "accepted"]
            t = summary_table(g)
            t.columns = ["mean", "SD", "min", "max", "n"]
            t["n"] = t["n"].astype(int)
            out[str(aid)] = t
        return out

    def format_summary(self, float_format: str = "{:.3f}") -> str:
        """The summary as readable text: one table per atlas over its accepted registrations
        (see :meth:`summary_blocks`), each rejected one named with its reasons."""
        blocks = []
        rejected = self.rejected()
        for aid, t in self.summary_blocks().items():
            n = int(t["n"].max()) if len(t) else 0
            bad = rejected.get(aid, [])
            head = f"atlas {aid} ({n} patients)" if not bad else (
                f"atlas {aid} ({n} accepted patients; {len(bad)} rejected by the verdict, left "
                "out of this table: " + "; ".join(f"{p}: {w}" for p, w in bad) + ")")
            blocks.append(head + "\n" + t.to_string(float_format=float_format.format))
        text = "\n\n".join(blocks) if blocks else "(no results)"
        notes = [n for a, n in zip(self.excluded, self.exclusion_notes(), strict=True)
                 if self.excluded[a]]
        return text + ("\n\n" + "\n".join(notes) if notes else "")

    def save(self, out_dir, stem: str = "cohort") -> dict[str, Path]:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths = {"csv": out / f"{stem}_results.csv", "parquet": out / f"{stem}_results.parquet",
                 "summary": out / f"{stem}_summary.csv",
                 "summary_txt": out / f"{stem}_summary.txt"}
        self.results.to_csv(paths["csv"], index=False)
        if write_parquet(self.results, paths["parquet"]) is None:  # no pyarrow: CSV only
            del paths["parquet"]
        self.summary.to_csv(paths["summary"])
        paths["summary_txt"].write_text(self.format_summary() + "\n")
        return paths


def _atlas_id(atlas) -> str:
    return str(getattr(atlas, "name", "atlas"))


def cohort_study(
    entries: list[ManifestEntry],
    atlases,
    *,
    seed: int = 0,
    n_points: int = 1000,
    all_vertices: bool = False,
    noise_mm: float = 0.0,
    model: str = "affine",
    store=None,
    workers: int | None = None,
    scheduler=None,
    progress: bool = True,
    exclude: dict | None = None,
    exclude_atlas_bone: bool = True,
    **registration_options,
) -> CohortStudy:
    """Register every manifest patient to each atlas (an Atlas or a list of them).

    ``exclude``: ``{atlas_id: {patient ids}}`` to skip (e.g. the patient serving as atlas).
    ``exclude_atlas_bone``: also skip, per atlas, the patients that are its own bone (module
    doc); both end up in ``CohortStudy.excluded``. Summary: mean, SD, min, max, count per
    measurement and atlas.
    """
    atlases = [atlases] if isinstance(atlases, Atlas) or hasattr(atlases, "surface") else list(
        atlases)
    if store is not None and not isinstance(store, ResultStore):
        store = ResultStore(store)
    exclude = {str(k): set(v) for k, v in (exclude or {}).items()}
    client, own_client = (None, False) if scheduler is None else connect_scheduler(scheduler)
    try:
        return _cohort_study(entries, atlases, seed, n_points, all_vertices, noise_mm, model,
                             store, workers, client, progress, exclude, exclude_atlas_bone,
                             registration_options)
    finally:
        if own_client:
            client.close()


def _read_patient(item: tuple[ManifestEntry, bool]) -> tuple[MeshData, str | None]:
    """A manifest patient's mesh as arrays, and its :func:`mesh_identity` if wanted (on the
    scheduler's workers when there is one: it was a third of a 64-patient cohort's wall)."""
    entry, identity = item
    s = Surface.load(entry.mesh, name=entry.id)
    return MeshData.from_surface(s), mesh_identity(s) if identity else None


def _without_arrays(read: tuple[MeshData, str | None]) -> tuple[MeshData, str | None]:
    return read[0].ref(), read[1]


def _read_on_workers(items, client, on_workers: dict) -> list:
    """Each patient's mesh read on a dask worker, where its registration will then run;
    only its key (and identity) comes back. A worker that cannot read a file (a cluster
    without this machine's files) leaves it to this process, as before: its mesh then
    travels with the job. ``on_workers`` gets the futures of the meshes read there."""
    from dask.distributed import wait

    # absolute: a worker's working directory is not this process's
    items = [(replace(e, mesh=Path(e.mesh).absolute()), want) for e, want in items]
    futures = client.map(_read_patient, items, pure=False)
    small = client.map(_without_arrays, futures, pure=False)
    wait(small)
    read = []
    for (e, want), f, r in zip(items, futures, small, strict=True):
        if r.status == "finished":
            read.append(r.result())
            on_workers[e.id] = f
        else:
            read.append(_read_patient((e, want)))  # raises here what it raises
    return read


def _inputs(jobs, on_workers: dict) -> list | None:
    """Per job, the future of its patient's mesh on the workers, or None where the mesh
    was read here and travels with its job; the futures of patients with no job left (a
    resumed study) are let go."""
    futures = [on_workers.pop(j.entry.id, None) for j in jobs]
    on_workers.clear()
    return futures if any(f is not None for f in futures) else None


def _cohort_study(entries, atlases, seed, n_points, all_vertices, noise_mm, model, store,
                  workers, scheduler, progress, exclude, exclude_atlas_bone,
                  registration_options) -> CohortStudy:
    # a patient's identity is needed unless its manifest base_key settles every atlas
    atlas_keys = {mesh_identity(a.surface) for a in atlases} if exclude_atlas_bone else set()
    wanted_identity = [any(getattr(e, "base_key", None) != k for k in atlas_keys)
                       for e in entries]
    items = list(zip(entries, wanted_identity, strict=True))
    on_workers: dict = {}  # entry id -> future of its _read_patient, kept on the workers
    read = _read_on_workers(items, scheduler, on_workers) if scheduler is not None else [
        _read_patient(x) for x in items]
    meshes = {e.id: m for e, (m, _) in zip(entries, read, strict=True)}
    identities = {e.id: i for e, (_, i) in zip(entries, read, strict=True) if i is not None}
    if exclude_atlas_bone:
        for a in atlases:
            own = atlas_bone_patients(entries, a, identities=identities)
            exclude.setdefault(_atlas_id(a), set()).update(own)
    excluded = {_atlas_id(a): sorted(exclude.get(_atlas_id(a), set())
                                     & {e.id for e in entries}) for a in atlases}
    options = dict(registration_options)
    config = dict(study="cohort", seed=int(seed),
                  n_points=None if all_vertices else int(n_points),
                  all_vertices=bool(all_vertices), noise_mm=float(noise_mm), options=options,
                  model=model)
    atlas_data = []
    for a in atlases:
        aid = _atlas_id(a)
        if a.landmarks is None:
            raise KneenavError(f"atlas {aid!r} has no landmarks")
        atlas_data.append((aid, MeshData.from_surface(a.surface), a.landmarks,
                           landmarks_hash(a.landmarks)))
    jobs, wanted = [], set()
    for e in entries:
        mesh = meshes.pop(e.id)
        lm = _landmarks_file(e)
        # landmarks detected (in the job) are a function of the mesh and the side
        lm_hash = landmarks_hash(lm) if lm is not None else f"detected/{e.side}"
        todo = []
        for aid, amesh, alm, alm_hash in atlas_data:
            if e.id in exclude.get(aid, ()):
                continue
            key = f"cohort/{aid}/{e.id}"
            wanted.add(key)
            fp = fingerprint(**config, atlas_mesh=amesh.key, atlas_landmarks=alm_hash,
                             patient_mesh=mesh.key, patient_landmarks=lm_hash)
            if not check_resumable(store, key, fp):
                todo.append(AtlasData(aid, amesh, alm, fp))
        if todo:
            jobs.append(CohortJob(e, mesh, lm, tuple(todo), int(seed), int(n_points),
                                  bool(all_vertices), float(noise_mm), model, options))
    records = run_jobs(jobs, store, workers=workers, scheduler=scheduler, progress=progress,
                       desc="cohort registrations",
                       inputs=_inputs(jobs, on_workers))
    if store is not None:
        records = [r for r in store.records() if r["key"] in wanted]
    df = records_frame(records)
    return CohortStudy(results=df, summary=summary_table(df, by="atlas") if len(df) else df,
                       excluded=excluded)


@dataclass(frozen=True, eq=False)
class PatientAtlasStudy:
    """Default atlas vs patient-as-atlas over the same patients, with t- and F-tests."""

    results: pd.DataFrame
    comparison: pd.DataFrame
    default_atlas: str
    patient_atlas: str
    #: per atlas id: the patients left out as that atlas's own bone
    excluded: dict = field(default_factory=dict)

    def save(self, out_dir) -> dict[str, Path]:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths = {"csv": out / "patient_atlas_results.csv",
                 "parquet": out / "patient_atlas_results.parquet",
                 "comparison": out / "patient_atlas_comparison.csv",
                 "table": out / "patient_atlas_comparison.txt"}
        self.results.to_csv(paths["csv"], index=False)
        if write_parquet(self.results, paths["parquet"]) is None:  # no pyarrow: CSV only
            del paths["parquet"]
        self.comparison.to_csv(paths["comparison"])
        paths["table"].write_text(self.format_table() + "\n")
        return paths

    def format_table(self) -> str:
        with pd.option_context("display.width", 200, "display.max_columns", 30,
                               "display.float_format", "{:.4g}".format):
            notes = [exclusion_note(a, ids) for a, ids in self.excluded.items() if ids]
            return (f"{self.default_atlas} vs {self.patient_atlas} as atlas "
                    f"(t-test alpha {T_TEST_ALPHA}, F-test alpha {F_TEST_ALPHA})\n"
                    + self.comparison.to_string()
                    + ("\n" + "\n".join(notes) if notes else ""))


def patient_as_atlas_study(
    entries: list[ManifestEntry],
    patient_id: str,
    default_atlas: Atlas,
    **kwargs,
) -> PatientAtlasStudy:
    """Make ``patient_id`` the atlas, register all others to it and to ``default_atlas``.

    Against each atlas the patients that are its own bone are left out (for the patient
    atlas: those deformed from the same real femur as ``patient_id``); the t- and F-tests
    compare the two groups' accepted registrations. Keyword arguments as for
    :func:`cohort_study`.
    """
    chosen = [e for e in entries if e.id == patient_id]
    if not chosen:
        raise KneenavError(f"patient {patient_id!r} is not in the manifest "
                           f"(ids: {[e.id for e in entries][:20]})")
    surface, lm = load_entry(chosen[0])
    patient_atlas = Atlas(surface, lm, f"patient-{patient_id}")
    others = [e for e in entries if e.id != patient_id]
    exclude = {str(k): set(v) for k, v in kwargs.pop("exclude", {}).items()}
    if kwargs.get("exclude_atlas_bone", True) and chosen[0].base_key:
        exclude.setdefault(patient_atlas.name, set()).update(
            e.id for e in others if e.base_key == chosen[0].base_key)
    study = cohort_study(others, [default_atlas, patient_atlas], exclude=exclude, **kwargs)
    df = study.results
    da, pa = _atlas_id(default_atlas), patient_atlas.name
    ok = df["verdict"] == "accepted" if "verdict" in df.columns else True
    a = df[(df["atlas"] == da) & ok].set_index("patient").sort_index()
    b = df[(df["atlas"] == pa) & ok].set_index("patient").sort_index()
    for name, g in ((da, a), (pa, b)):
        if len(g) < 2:
            raise KneenavError(
                f"only {len(g)} registration(s) to atlas {name} were accepted by the verdict "
                f"(of {int((df['atlas'] == name).sum())}, after leaving out the atlas's own "
                "bone): the t/F tests need two or more; use more patients")
    comp = compare_atlases(a, b, TRE_FIELDS, names=("default", "patient"))
    return PatientAtlasStudy(df, comp, da, pa, study.excluded)
