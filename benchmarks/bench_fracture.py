"""Benchmark: time per fracture case of the automatic malalignment pipeline (target <= 5 s).

Simulates N cases of a real femur (MC22 right, the three configurations of the study in
turn), then times ``kneenav.fracture.malalignment`` per case with the default atlas (LHDL)
and with the patient's own femur (the oracle), in this process. The peer measured in the
same process is one rigid ICP of the proximal fragment's 600 points to the atlas from a
good start (the building block the pipeline runs ~20-40 of); the paper took 6 min 24 s
per case, 3 min of it manual. Prints medians, the ratio to the peer and the CPU time
(wall time depends on what else the machine runs), and the default atlas again without the
whole-surface refit (``refined=False``). Not a test.

    python benchmarks/bench_fracture.py [--cases 6] [--seed 0]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from kneenav import Surface, load_default_atlas
from kneenav.anatomy.detection import detect_landmarks
from kneenav.atlas import Atlas
from kneenav.cohort.synthetic import FEMURS
from kneenav.fracture.frame import fracture_frame
from kneenav.fracture.malalignment import malalignment
from kneenav.fracture.simulate import simulate_fracture
from kneenav.registration import RIGID, icp

PAPER_S = 6 * 60 + 24
CONFIGS = ((20.0, 0.0, 1, None), (40.0, 20.0, 2, 305.0), (65.0, 10.0, 3, 305.0))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    s = Surface.load(FEMURS / "MC22_femur_r.ply")
    lm = detect_landmarks(s)
    rng = np.random.default_rng(args.seed)
    cases = []
    for i in range(args.cases):
        gap, obl, pieces, fov = CONFIGS[i % 3]
        cases.append(simulate_fracture(s, lm, rng, gap_mm=gap, oblique_deg=obl,
                                       comminution_pieces=pieces, fov_mm=fov))
    lhdl = load_default_atlas()
    # name -> (atlas, refined): the default, the oracle, and the default without the
    # whole-surface refit (what it costs, in the same run)
    atlases = {"LHDL (default)": (lhdl, True), "own (oracle)": (Atlas(s, lm, "own"), True),
               "LHDL, no refit": (lhdl, False)}
    from tqdm.auto import tqdm

    times = {name: [] for name in atlases}
    cpu = {name: [] for name in atlases}
    peer = []
    A = lhdl
    for name, (atlas, refined) in atlases.items():
        malalignment(cases[0].proximal, cases[0].distal, list(cases[0].comminution), "right",
                     atlas, refined=refined)  # warm caches (atlas frame, coarse copy)
        for c in tqdm(cases, desc=name):
            t, tc = time.perf_counter(), time.process_time()
            r = malalignment(c.proximal, c.distal, list(c.comminution), "right", atlas,
                             refined=refined)
            times[name].append(time.perf_counter() - t)
            cpu[name].append(time.process_time() - tc)
            if name == "LHDL (default)":
                P = np.asarray(c.proximal.sample(600))
                T = r.proximal_to_atlas
                T = np.diag(np.r_[1.0 / np.asarray(r.scales), 1.0]) @ T  # rigid part
                Fa = fracture_frame(A.landmarks)
                t = time.perf_counter()
                icp(P, A.surface, init=Fa @ T, model=RIGID)
                peer.append(time.perf_counter() - t)
    p = float(np.median(peer))
    print(f"{args.cases} cases of MC22_femur_r; peer: one rigid ICP of 600 points, median "
          f"{p * 1e3:.0f} ms")
    for name in atlases:
        w, c = float(np.median(times[name])), float(np.median(cpu[name]))
        print(f"  {name:16s} median {w:5.2f} s wall ({c:5.2f} s CPU), max "
              f"{max(times[name]):5.2f} s; {w / p:5.0f} x the peer; paper {PAPER_S} s "
              f"({PAPER_S / w:.0f} x slower); target <= 5 s: {'met' if w <= 5 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
