"""CT pipeline speed on a clinical-size synthetic CT (512 x 512 x 637, 0.8 mm voxels).

Read to robot parameters (the paper's 48 s on a laptop; the target is <= 20 s on 2 cores),
each stage timed, median of ``--repeats``; peers measured in the same process: the
published slice sweep vs split components for fragment identification, and point-to-plane
ICP alone vs NDT + ICP for the registration.

    python benchmarks/bench_ct.py [--repeats 3] [--femur LHDL_CT_femur_r.ply] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from kneenav import Surface
from kneenav.ct import bone_surface, crop_to_bone
from kneenav.ct.fragments import SliceSweep, SplitComponents, identify_fragments
from kneenav.ct.simulate import simulate_fracture
from kneenav.fracture.reduction import REDUCTION_THRESHOLD_HU, reduce_fracture, reduction_errors
from kneenav.volume import read_volume, write_volume

FEMURS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "femurs"


def timed(f, *a, **k):
    t = time.perf_counter()
    out = f(*a, **k)
    return out, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--femur", default="LHDL_CT_femur_r.ply")
    ap.add_argument("--keep", help="folder to keep the synthetic CT in")
    ap.add_argument("--reuse", action="store_true", help="reuse the CT and truth in --keep")
    args = ap.parse_args()
    folder = Path(args.keep or tempfile.mkdtemp(prefix="bench_ct_"))
    folder.mkdir(parents=True, exist_ok=True)
    nii, niigz = folder / "ct.nii", folder / "ct.nii.gz"
    if args.reuse and (folder / "truth.json").is_file():
        truth = np.asarray(json.loads((folder / "truth.json").read_text())["transform"])
        print(f"reusing {nii}")
    else:
        surface = Surface.load(FEMURS / args.femur)
        case, t_sim = timed(simulate_fracture, surface, "oblique", "small",
                            rng=np.random.default_rng(0), voxel_mm=0.8, shape=(512, 512, 637))
        print(f"synthetic CT {case.ct.shape_xyz} voxels of 0.8 mm, {args.femur}, oblique/small "
              f"({case.info['translation_mm']:.1f} mm, {case.info['rotation_deg']:.1f} deg): "
              f"simulated in {t_sim:.1f} s (not part of the pipeline)")
        write_volume(case.ct, nii)
        write_volume(case.ct, niigz)
        (folder / "truth.json").write_text(json.dumps(case.truth_dict()))
        truth = case.reduction

    stages: dict[str, list[float]] = {}
    errs = []
    for _ in range(args.repeats):
        vol, t_read = timed(read_volume, nii)
        red, t_all = timed(reduce_fracture, vol)
        stages.setdefault("read (.nii)", []).append(t_read)
        for k, v in red.times_s.items():
            stages.setdefault(k, []).append(v)
        stages.setdefault("total read -> robot parameters", []).append(t_read + t_all)
        errs.append(reduction_errors(red.transform, truth, red.distal_points))
    _, t_gz = timed(read_volume, niigz)
    print(f"\nmedian of {args.repeats} runs, read to robot parameters:")
    for k, v in stages.items():
        print(f"  {k:34s} {statistics.median(v):7.2f} s")
    print(f"  {'(read .nii.gz instead)':34s} {t_gz:7.2f} s")
    e_mm, e_deg = np.median(np.array(errs), axis=0)
    print(f"error vs truth: {e_mm:.3f} mm (fracture-surface points, mean), {e_deg:.3f} deg; "
          f"paper: 48 s on a laptop, target <= 20 s")
    print(f"verdict: {red.verdict.summary()}")

    # peers in the same process
    vol = read_volume(nii)
    _, t_mesh = timed(bone_surface, vol, 300.0)
    print(f"\nkneenav ct mesh (300 HU, whole CT): {t_mesh:.2f} s")
    sub = crop_to_bone(vol, REDUCTION_THRESHOLD_HU)
    t_split = statistics.median(timed(identify_fragments, sub, method=SplitComponents())[1]
                                for _ in range(args.repeats))
    t_sweep = statistics.median(timed(identify_fragments, sub, method=SliceSweep())[1]
                                for _ in range(args.repeats))
    print(f"fragments: split components {t_split:.2f} s, published slice sweep {t_sweep:.2f} s "
          f"(ratio {t_split / t_sweep:.2f})")
    reg_ndt = statistics.median(stages["registration"])
    icp_only = [reduce_fracture(vol, coarse=False).times_s["registration"]
                for _ in range(args.repeats)]
    print(f"registration: NDT + ICP {reg_ndt:.2f} s, ICP alone {statistics.median(icp_only):.2f} s"
          f" (ratio {reg_ndt / statistics.median(icp_only):.2f})")


if __name__ == "__main__":
    main()
