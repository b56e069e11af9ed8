"""Robustness of the method from perturbed starts: success rate, false minima, time per trial.

For each patient (the shared real femurs MC22 right and left, and synthetic femurs derived
from them; never the atlas's own bone) 1000 points with 0.3 mm noise are sampled on
kneenav's digitization regions and registered to the default atlas from the method's
initial alignment perturbed by R deg about a random axis through the atlas knee centre and
T mm along it (15/10, the protocol, and 30/20), ``--trials`` times each.

A trial **succeeds** when its registration lands within 1 mm / 1 deg (largest difference
of any TRE field) of the patient's reference registration (from the unperturbed start);
otherwise it ended in a **false minimum**. An accepted false minimum would be a silent
error; the verdict's rejections are counted too. Each trial is run twice in the same
process, by today's method (:func:`kneenav.method.run_method`: with the basin check) and by
the bare staged registration (``register``, no basin check), so the time ratio compares
like with like on this noisy machine.

    python benchmarks/bench_robustness.py [--trials 100] [--synthetic 12] [--workers 2]
"""

from __future__ import annotations

import argparse
import time
from multiprocessing import Pool

import numpy as np
import pandas as pd
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from kneenav.anatomy import detect_landmarks
from kneenav.anatomy.regions import digitization_points
from kneenav.atlas import load_default_atlas
from kneenav.cohort.synthetic import FEMURS, synthetic_cohort
from kneenav.errors import KneenavError
from kneenav.evaluation.tre import TRE_FIELDS, tre
from kneenav.method import initial_alignment, run_method
from kneenav.registration import register
from kneenav.surface import Surface
from kneenav.transforms import perturbation

STARTS = ((15.0, 10.0), (30.0, 20.0))
_STATE: dict = {}


def _patients(n_synthetic: int):
    out = []
    for stem, side in (("MC22_femur_r", "right"), ("MC22_femur_l", "left")):
        s = Surface.load(FEMURS / f"{stem}.ply", name=stem)
        out.append((stem, s, detect_landmarks(s, side=side)))
    # every third synthetic femur derives from the atlas's own bone (LHDL): leave those out
    cohort = [f for f in synthetic_cohort(n_synthetic * 3 // 2 + 3, 7)
              if not f.base.startswith("LHDL")][:n_synthetic]
    return out + [(f.id, f.surface, f.landmarks) for f in cohort]


def _init(n_synthetic):
    _STATE["atlas"] = load_default_atlas()
    _STATE["patients"] = _patients(n_synthetic)


def _diff(a, b) -> float:
    return max(abs(getattr(a, f) - getattr(b, f)) for f in TRE_FIELDS)


def _job(args):
    i, k, rot, tr = args
    atlas = _STATE["atlas"]
    alm = atlas.landmarks
    name, s, lm = _STATE["patients"][i]
    cache = _STATE.setdefault("ref", {})
    with threadpool_limits(1):
        if i not in cache:
            P = digitization_points(s, lm, n=1000, noise_mm=0.3,
                                    rng=np.random.default_rng(1000 + i))
            init = initial_alignment(lm, alm)
            ref = run_method(P, atlas, init=init, labels=None)
            cache[i] = (P, init, tre(lm, ref.patient_to_atlas, alm))
        P, init, eref = cache[i]
        D = perturbation(np.random.default_rng([i, k, int(rot)]), alm.knee_center, rot, tr)
        t0 = time.perf_counter()
        try:
            bare = register(P, atlas.surface, D @ init)
            d_bare = _diff(tre(lm, bare.transform, alm), eref)
        except KneenavError:
            d_bare = np.inf
        t_bare = time.perf_counter() - t0
        t0 = time.perf_counter()
        try:
            m = run_method(P, atlas, init=D @ init, labels=None)
            d = _diff(tre(lm, m.patient_to_atlas, alm), eref)
            acc, sw = m.accepted, m.basin.switched
        except KneenavError:
            d, acc, sw = np.inf, False, False
        t_method = time.perf_counter() - t0
    return dict(patient=name, start=f"{rot:g}/{tr:g}", trial=k, d=d, accepted=acc,
                switched=sw, d_bare=d_bare, t_method=t_method, t_bare=t_bare)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--synthetic", type=int, default=12)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--csv", help="write every trial here")
    args = ap.parse_args(argv)
    _init(args.synthetic)
    n = len(_STATE["patients"])
    tasks = [(i, k, rot, tr) for rot, tr in STARTS for i in range(n) for k in range(args.trials)]
    with Pool(args.workers, initializer=_init, initargs=(args.synthetic,)) as pool:
        rows = list(tqdm(pool.imap_unordered(_job, tasks, chunksize=args.trials),
                         total=len(tasks), desc="robustness trials", unit="trial"))
    df = pd.DataFrame(rows)
    if args.csv:
        df.to_csv(args.csv, index=False)
    df["ok"] = df.d < 1.0
    df["ok_bare"] = df.d_bare < 1.0
    df["silent"] = ~df.ok & df.accepted
    g = df.groupby("start")
    table = pd.DataFrame({
        "trials": g.size(),
        "success %": 100 * g.ok.mean(),
        "false minima": g.apply(lambda x: int((~x.ok).sum()), include_groups=False),
        "accepted false minima": g.silent.sum(),
        "rejected": g.apply(lambda x: int((~x.accepted).sum()), include_groups=False),
        "basin switched": g.switched.sum(),
        "bare success %": 100 * g.ok_bare.mean(),
        "median ms (method)": 1e3 * g.t_method.median(),
        "median ms (bare register)": 1e3 * g.t_bare.median(),
    })
    table["time ratio"] = table["median ms (method)"] / table["median ms (bare register)"]
    print(f"{n} patients (MC22 right, MC22 left, {n - 2} synthetic; never the atlas's bone), "
          f"{args.trials} trials per start, 1000 points, 0.3 mm noise, default atlas")
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(table.round(2).to_string())
    bad = df[~df.ok]
    if len(bad):
        print("\nfalse minima by patient:")
        print(bad.groupby(["start", "patient"]).size().to_string())


if __name__ == "__main__":
    main()
