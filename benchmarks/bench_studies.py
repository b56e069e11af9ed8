"""Benchmark: the full sensitivity study, 15 synthetic patients x 100 trials x 1000 points.

Runs on local cores (ProcessPool); prints wall time, the per-registration median (rigid +
affine) and Table 1. Not a test.

    python benchmarks/bench_studies.py [--patients 15] [--trials 100] [--points 1000]
                                       [--workers N] [--tolerance 1e-6]
"""

from __future__ import annotations

import argparse
import time

from kneenav.atlas import Atlas, load_default_atlas
from kneenav.cohort import synthetic_cohort
from kneenav.evaluation import sensitivity_study


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--patients", type=int, default=15)
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--tolerance", type=float, default=None)
    ap.add_argument("--seed", type=int, default=2024)
    args = ap.parse_args(argv)
    atlas = load_default_atlas()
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
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
