"""Benchmark: the full sensitivity study, 15 synthetic patients x 100 trials x 1000 points.

Runs on local cores (ProcessPool); prints wall time, the per-registration median (rigid +
affine) and Table 1. Not a test.

    python benchmarks/bench_studies.py [--patients 15] [--trials 100] [--points 1000]
                                       [--workers N] [--tolerance 1e-6]
                                       [--save-trials CSV] [--compare CSV]

The identity check of a speed change (issue 12): save the 300-trial study before it and
compare after, e.g. ``--patients 3 --trials 100 --save-trials before.csv`` then
``--patients 3 --trials 100 --compare before.csv``; the largest TRE difference per trial
(deg and mm) and the RMS difference are printed. ``--tracker grid`` runs ICP on the candidate
grid (kneenav.closest_grid), ``--plane-max-move-mm 8`` with point-to-plane trial steps of up to
8 mm (fewer iterations, another trajectory), ``--normals closest`` with point-to-plane steps
along the closest-point directions instead of the face normals.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pandas as pd

from kneenav.atlas import Atlas, load_default_atlas
from kneenav.cohort import synthetic_cohort
from kneenav.evaluation import sensitivity_study
from kneenav.evaluation.tre import TRE_FIELDS
from kneenav.surface import Surface


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--patients", type=int, default=15)
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--tolerance", type=float, default=None)
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--save-trials", default=None, help="write the per-trial table (CSV)")
    ap.add_argument("--compare", default=None, help="compare per-trial TRE to a saved CSV")
    ap.add_argument("--scheduler-ratio", type=int, default=None, metavar="N_PATIENTS",
                    help="instead: the cohort study of N synthetic patients through a local "
                         "dask scheduler with 1 and then 2 workers; prints the throughput ratio")
    ap.add_argument("--jitter-atlas-mm", type=float, default=None, metavar="MM",
                    help="move every atlas vertex by up to MM (e.g. 1e-9): shows how far "
                         "the results move for rounding-level changes of exact distances")
    ap.add_argument("--permute-atlas-faces", type=int, default=None, metavar="SEED",
                    help="shuffle the atlas's triangle order (same surface): shows how far "
                         "the results move when an exact engine breaks distance ties "
                         "(closest point on a shared edge or vertex) differently")
    ap.add_argument("--plane-max-move-mm", type=float, default=None, metavar="MM",
                    help="instead of kneenav.registration.icp.PLANE_MAX_MOVE_MM (and the "
                         "switch PLANE_SWITCH_MM): how far a point-to-plane trial step may "
                         "move the points (issue 12: fewer iterations, another trajectory)")
    ap.add_argument("--normals", choices=("face", "closest"), default=None,
                    help="instead of kneenav.registration.icp.DEFAULT_NORMALS: the "
                         "point-to-plane steps' linearisation (closest: along the "
                         "closest-point directions)")
    ap.add_argument("--tracker", choices=("list", "grid"), default=None,
                    help="closest-point tracker of ICP (kneenav.closest.TRACKER_KIND)")
    args = ap.parse_args(argv)
    import importlib

    icp = importlib.import_module("kneenav.registration.icp")
    if args.plane_max_move_mm is not None:  # module settings: forked workers inherit them
        icp.PLANE_MAX_MOVE_MM = icp.PLANE_SWITCH_MM = args.plane_max_move_mm
    if args.normals is not None:
        icp.DEFAULT_NORMALS = args.normals
    if args.tracker is not None:
        from kneenav import closest

        closest.TRACKER_KIND = args.tracker
    atlas = load_default_atlas()
    if args.scheduler_ratio:
        return scheduler_ratio(atlas, args.scheduler_ratio, args.points, args.seed)
    if args.jitter_atlas_mm is not None:
        S = atlas.surface
        jit = np.random.default_rng(0).uniform(-1, 1, S.vertices.shape) * args.jitter_atlas_mm
        atlas = Atlas(Surface(S.vertices + jit, S.faces, name=S.name), atlas.landmarks,
                      atlas.name)
    if args.permute_atlas_faces is not None:
        S = atlas.surface
        perm = np.random.default_rng(args.permute_atlas_faces).permutation(len(S.faces))
        atlas = Atlas(Surface(S.vertices, S.faces[perm], name=S.name), atlas.landmarks,
                      atlas.name)
    t = time.perf_counter()
    cohort = synthetic_cohort(args.patients, args.seed)
    patients = {f.id: Atlas(f.surface, f.landmarks, f.id) for f in cohort}
    print(f"cohort of {len(patients)} built in {time.perf_counter() - t:.1f} s")
    opts = {} if args.tolerance is None else {"tolerance": args.tolerance}
    t = time.perf_counter()
    r = sensitivity_study(patients, atlas, trials=args.trials, n_points=args.points,
                          seed=args.seed, workers=args.workers, progress=True, **opts)
    wall = time.perf_counter() - t
    n = len(r.trials)
    print(f"\n{n} registrations ({args.patients} patients x {args.trials} trials x "
          f"{args.points} points) in {wall:.1f} s wall; per registration median "
          f"{r.trials.time_s.median() * 1e3:.1f} ms (rigid + affine), "
          f"{r.n_local_minima} trials in a worse local minimum")
    print(r.format_table())
    if args.save_trials:
        r.trials.to_csv(args.save_trials, index=False)
    if args.compare:
        compare(r.trials, pd.read_csv(args.compare))
    return 0


def _warm() -> None:
    """Load kneenav, numba's compiled kernels and the atlas tree in a dask worker."""
    import numpy as np

    load_default_atlas().surface.closest_raw(np.zeros((1, 3)))


def scheduler_ratio(atlas, n_patients: int, n_points: int, seed: int) -> int:
    """Cohort registrations per second through a local dask scheduler, 1 vs 2 workers (one
    thread each, separate processes; workers warmed up before the clock starts)."""
    import tempfile

    from dask.distributed import Client, LocalCluster

    from kneenav.cohort import cohort_study, read_manifest, synthetic_manifest

    with tempfile.TemporaryDirectory() as tmp:
        entries = read_manifest(synthetic_manifest(f"{tmp}/cohort", n_patients, seed))
        rates = {}
        for n in (1, 2):
            with LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                              dashboard_address=None) as cluster, Client(cluster) as client:
                client.run(_warm)
                t = time.perf_counter()
                c = cohort_study(entries, atlas, scheduler=client, progress=False,
                                 n_points=n_points, seed=seed)
                wall = time.perf_counter() - t
            rates[n] = len(c.results) / wall
            print(f"{n} worker(s): {len(c.results)} cohort registrations in {wall:.1f} s "
                  f"({rates[n]:.2f} /s)")
    print(f"throughput 2 workers / 1 worker: {rates[2] / rates[1]:.2f}x (2 = linear)")
    return 0


def compare(now: pd.DataFrame, before: pd.DataFrame) -> None:
    """Largest per-trial difference of every TRE field (deg/mm), RMS and verdicts."""
    keys = ["patient", "trial"]
    m = now.merge(before, on=keys, suffixes=("", "_before"))
    print(f"\ncompared {len(m)} trials with {len(before)} saved")
    for c in [*TRE_FIELDS, "rms_mm", "rigid_rms_mm"]:
        if c in now.columns and f"{c}_before" in m.columns:
            d = (m[c].astype(float) - m[f"{c}_before"].astype(float)).abs()
            print(f"  {c:<34} max |diff| {d.max():.2e}  (trials > 1e-3: {int((d > 1e-3).sum())})")
    for c in ("verdict", "local_minimum", "failure"):
        if c in now.columns and f"{c}_before" in m.columns:
            a = m[c].astype(object).fillna("").astype(str)
            b = m[f"{c}_before"].astype(object).fillna("").astype(str)
            print(f"  {c:<34} trials changed: {int((a != b).sum())}")


if __name__ == "__main__":
    raise SystemExit(main())
