"""The fracture malalignment study over a cohort (``kneenav study fracture``).

Every manifest femur (or synthetic one) is fractured virtually in up to three
configurations (Crookshank et al. 2014: short transverse gap with one comminution piece;
medium oblique gap, two pieces, 30.5 cm field of view; long gap, three pieces, 30.5 cm),
with a known malalignment, and measured by :func:`kneenav.fracture.malalignment.
malalignment` against one atlas. One record per (femur, configuration), appended to the
store as it finishes: a re-run with the same arguments skips finished cases and refuses to
mix another configuration's records. The case's random draws come from
``SeedSequence(seed, (id_key(femur), configuration))``. Femurs that are the atlas's own
bone (or deformations of it) are left out and listed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from ..atlas import Atlas
from ..cohort.bases import atlas_bone_patients
from ..cohort.manifest import ManifestEntry
from ..cohort.runner import load_entry
from ..errors import KneenavError
from ..evaluation.runner import (
    MeshData,
    ResultStore,
    check_resumable,
    derive_seed,
    fingerprint,
    landmarks_hash,
    run_jobs,
)

__all__ = ["CONFIGURATIONS", "DOFS", "FractureJob", "fracture_study", "simulate_configuration",
           "summary"]

DOFS = ("x_mm", "y_mm", "z_mm", "flexion_extension_deg", "varus_valgus_deg", "rotation_deg",
        "leg_length_mm")
#: (gap range mm, oblique range deg, comminution pieces, field of view mm or None)
CONFIGURATIONS = (
    ((7.5, 25.0), (0.0, 0.0), 1, None),
    ((25.0, 50.0), (10.0, 30.0), 2, 305.0),
    ((50.0, 76.0), (0.0, 20.0), 3, 305.0),
)


def simulate_configuration(surface, landmarks, config: int, rng: np.random.Generator):
    """One simulated case of configuration ``config`` (:data:`CONFIGURATIONS`): its gap and
    obliquity drawn from ``rng`` in that order, then the fracture itself from the same
    ``rng`` (:func:`kneenav.fracture.simulate.simulate_fracture`)."""
    from .simulate import simulate_fracture

    (g0, g1), (o0, o1), pieces, fov = CONFIGURATIONS[config]
    gap = rng.uniform(g0, g1)
    return simulate_fracture(surface, landmarks, rng, gap_mm=gap,
                             oblique_deg=rng.uniform(o0, o1), comminution_pieces=pieces,
                             fov_mm=fov)


@dataclass(frozen=True, eq=False)
class FractureJob:
    """One femur, one configuration, one atlas (picklable; one record)."""

    entry: ManifestEntry
    config: int
    atlas_id: str
    atlas_mesh: MeshData
    atlas_landmarks: object
    seed: int
    fingerprint: str
    n_records: int = 1

    @property
    def key(self) -> str:
        return f"fracture/{self.atlas_id}/{self.entry.id}/c{self.config}"

    def __call__(self) -> list[dict]:
        from .malalignment import malalignment, score

        rec = {"key": self.key, "fingerprint": self.fingerprint, "patient": self.entry.id,
               "config": self.config, "atlas": self.atlas_id}
        try:
            surface, lm = load_entry(self.entry)
            rng = np.random.default_rng(derive_seed(self.seed, self.entry.id, self.config))
            case = simulate_configuration(surface, lm, self.config, rng)
            rec.update(side=lm.side, gap_mm=case.truth["gap_mm"],
                       shortest_visible_mm=case.truth["shortest_visible_mm"],
                       truth={k: case.truth[k] for k in DOFS})
            atlas = Atlas(self.atlas_mesh.surface(), self.atlas_landmarks, self.atlas_id)
            r = malalignment(case.proximal, case.distal, list(case.comminution), lm.side,
                             atlas)
        except KneenavError as exc:  # recorded; the study goes on
            rec.update(ok=False, reason=f"{self.entry.id} config {self.config}: {exc}")
            return [rec]
        d = r.as_dict()
        rec.update(ok=True, estimate={k: d[k] for k in DOFS},
                   error=score(d, case.truth)["error"], proximal_rms_mm=r.proximal_rms_mm,
                   distal_rms_mm=r.distal_rms_mm, rotation_ambiguous=r.rotation_ambiguous,
                   fits_converged=r.fits_converged,
                   overlap_after=r.after_reduction.overlap, time_s=r.time_s,
                   accepted=r.accepted, unreliable=list(r.unreliable),
                   reasons=list(r.reasons), femoral_head_in_view=r.femoral_head_in_view,
                   side_check=d["side_check"])
        return [rec]


def fracture_study(entries: list[ManifestEntry], atlas: Atlas, *, configurations: int = 3,
                   seed: int = 0, store: ResultStore | None = None, workers: int | None = None,
                   scheduler=None, progress: bool = True) -> tuple[list[dict], list[str]]:
    """Run (or resume) the study; returns (this study's records, excluded femur ids)."""
    if not isinstance(configurations, int) or not 1 <= configurations <= len(CONFIGURATIONS):
        raise KneenavError(f"--configurations must be 1 to {len(CONFIGURATIONS)}, got "
                           f"{configurations}")
    lm = atlas.require_landmarks()
    from ..surface import Surface

    # a manifest femur without a recorded base is compared by its own mesh
    surfaces = {e.id: Surface.load(e.mesh, name=e.id) for e in entries if not e.base_key}
    excluded = atlas_bone_patients(entries, atlas, surfaces)
    mesh = MeshData.from_surface(atlas.surface)
    fp = fingerprint(study="fracture", seed=seed, atlas_mesh=mesh.key,
                     atlas_landmarks=landmarks_hash(lm))
    jobs = [FractureJob(e, c, atlas.name, mesh, lm, seed, fp)
            for e in entries if e.id not in excluded for c in range(configurations)]
    if not jobs:
        raise KneenavError(f"every femur is the atlas's own bone ({atlas.name}): nothing to "
                           "measure; use more femurs or another atlas")
    todo = [j for j in jobs if not check_resumable(store, j.key, fp)]
    done = [store.get(j.key) for j in jobs if j not in todo]
    done += run_jobs(todo, store, workers=workers, scheduler=scheduler, progress=progress,
                     desc="fracture cases")
    return done, excluded


def summary(records: list[dict]) -> pd.DataFrame:
    """Per DOF: mean, SD and max of |error| over the completed cases, and how many cases
    were completed and within tolerance (``attrs``: how many the verdict rejected (some DOF
    not vouched for; records without a verdict count as accepted), how many were flagged
    ``rotation_ambiguous`` or not ``fits_converged``, the median time per case)."""
    from .decompose import TOLERANCES

    ok = [r for r in records if r.get("ok")]
    if not ok:
        return pd.DataFrame()
    err = pd.DataFrame([r["error"] for r in ok])[list(DOFS)].abs()
    out = pd.DataFrame({"mean": err.mean(), "SD": err.std(ddof=1) if len(err) > 1 else 0.0,
                        "max": err.max(),
                        "within_tolerance": [int((err[k] <= TOLERANCES[k]).sum()) for k in DOFS],
                        "n": len(err)})
    out.attrs["rejected"] = sum(not r.get("accepted", True) for r in ok)
    out.attrs["ambiguous"] = sum(bool(r["rotation_ambiguous"]) for r in ok)
    out.attrs["not_converged"] = sum(not r["fits_converged"] for r in ok)
    out.attrs["time_s_median"] = float(np.median([r["time_s"] for r in ok]))
    return out
