"""Landmark detection on noisy, re-posed real femurs: how often is it refused, how often wrong?

Each of the shared femurs is moved by random rigid poses (half of them upside down) and
its vertices are jittered with Gaussian noise (0, 0.1, 0.2 mm per coordinate). Detection
on the variant is compared with the clean detection carried through the same pose:

* ``ok``: every point landmark within 15 mm and hip / knee centre within 5 mm;
* ``refused``: detection raised KneenavError (an honest answer);
* ``WRONG``: detection returned landmarks that fail the comparison above (silently wrong);
* ``crash``: any other exception.

Run:  python benchmarks/bench_detection_robustness.py [--poses 20] [--femurs DIR]
Prints one line per femur and noise level and the totals; exits 1 if anything is WRONG.
"""

from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from kneenav.anatomy import detect_landmarks
from kneenav.anatomy.landmarks import POINT_FIELDS
from kneenav.errors import KneenavError
from kneenav.surface import Surface
from kneenav.transforms import from_rotation_translation

NAMES = ("LHDL_CT_femur_r", "MC22_femur_r", "MC22_femur_l")
NOISE_MM = (0.0, 0.1, 0.2)


def random_pose(rng: np.random.Generator, upside_down: bool) -> np.ndarray:
    R = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
    if upside_down:
        R = R @ np.diag([1.0, -1.0, -1.0])
    return from_rotation_translation(R, rng.uniform(-300, 300, size=3))


def classify(lm, ref) -> tuple[str, float]:
    dev = {n: float(np.linalg.norm(getattr(lm, n) - getattr(ref, n))) for n in POINT_FIELDS}
    worst = max(dev.values())
    ok = worst < 15.0 and dev["hip_center"] < 5.0 and dev["knee_center"] < 5.0
    return ("ok" if ok else "WRONG"), dev["knee_center"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--femurs", default=str(Path(__file__).resolve().parents[2] / "shared"
                                            / "data" / "femurs"))
    args = ap.parse_args(argv)
    total = collections.Counter()
    reasons = collections.Counter()
    jobs = [(n, s) for n in NAMES for s in NOISE_MM]
    bar = tqdm(total=len(jobs) * args.poses, desc="detections")
    lines = []
    for name, sigma in jobs:
        surf = Surface.load(Path(args.femurs) / f"{name}.ply")
        ref = detect_landmarks(surf)
        rng = np.random.default_rng([args.seed, NAMES.index(name), int(sigma * 1000)])
        count = collections.Counter()
        for k in range(args.poses):
            T = random_pose(rng, upside_down=k % 2 == 1)
            moved = surf.transformed(T)
            V = moved.vertices + rng.normal(scale=sigma, size=moved.vertices.shape)
            variant = Surface(V, moved.faces, name=f"{name} pose {k} noise {sigma}")
            try:
                lm = detect_landmarks(variant)
                verdict, _knee_dev = classify(lm, ref.transformed(T))
            except KneenavError as exc:
                verdict = "refused"
                reasons[str(exc).split(":", 1)[1].strip()[:70]] += 1
            except Exception as exc:  # noqa: BLE001 -- counted and reported
                verdict = "crash"
                reasons[f"{type(exc).__name__}: {exc}"[:70]] += 1
            count[verdict] += 1
            bar.update()
        total.update(count)
        lines.append(f"{name:16s} noise {sigma:.1f} mm: " + ", ".join(
            f"{k} {count[k]}" for k in ("ok", "refused", "WRONG", "crash")))
    bar.close()
    print("\n".join(lines))
    n = sum(total.values())
    kinds = ("ok", "refused", "WRONG", "crash")
    print(f"total {n}: " + ", ".join(f"{k} {total[k]} ({100.0 * total[k] / n:.1f}%)"
                                     for k in kinds))
    for r, c in reasons.most_common():
        print(f"  {c:3d} x {r}")
    return 1 if total["WRONG"] or total["crash"] else 0


if __name__ == "__main__":
    sys.exit(main())
