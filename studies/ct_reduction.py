"""Accuracy of the CT fracture-reduction chain on synthetic truth, and the NDT ablation.

30 cases: 3 femurs x 3 fractures (oblique, transverse, wedge) x small/large displacement at
20 HU noise, plus 12 at 60 HU noise (3 femurs x oblique/transverse x small/large). Each case
is reduced twice: NDT + point-to-plane ICP (the chain) and point-to-plane ICP alone from the
same start poses. Errors: mean distance of the distal fracture-surface points under the
estimated vs the true reduction (mm) and the rotation between them (deg). A reduction
succeeds when both are within 1 mm and 1 deg.

    python studies/ct_reduction.py --out DIR [--quick]
    python studies/ct_reduction.py --surface

prints a table per case and the summary; writes DIR/ct_reduction.csv. Each reduction's
verdict is recorded (``accepted``, ``reasons``); ``silently_wrong`` counts accepted plans
that miss the success bounds. Wedge cases (4, 5, 10, 11, 16, 17; with ``--noisy-wedges``
also 30-35 at 60 HU) record the wedge's own error too (``wedge_error_mm``/``_deg``, on its
fracture points, against ``wedge_reduction`` of the truth); success is the distal's.
``--crop 0`` scans the whole femur; ``--only 0,3`` runs those
case numbers. ``--surface`` instead
scans each unbroken femur (0.8 mm) and prints the marching-cubes area and volume against the
source mesh's at 300 HU and at 770 HU (half way from soft tissue to cortex).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from kneenav import Surface
from kneenav.anatomy import detect_landmarks
from kneenav.ct.simulate import simulate_fracture
from kneenav.fracture.reduction import reduce_fracture, reduction_errors

FEMURS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "femurs"
NAMES = ("LHDL_CT_femur_r.ply", "MC22_femur_r.ply", "MC22_femur_l.ply")
SUCCESS_MM, SUCCESS_DEG = 1.0, 1.0


def cases(quick: bool = False, noisy_wedges: bool = False):
    out = [(f, fr, d, 20.0) for f in NAMES for fr in ("oblique", "transverse", "wedge")
           for d in ("small", "large")]
    out += [(f, fr, d, 60.0) for f in NAMES for fr in ("oblique", "transverse")
            for d in ("small", "large")]
    if noisy_wedges:  # cases 30-35
        out += [(f, "wedge", d, 60.0) for f in NAMES for d in ("small", "large")]
    return out[::5] if quick else out


def surface_accuracy() -> None:
    from kneenav.ct import bone_surface

    for name in NAMES:
        s = Surface.load(FEMURS / name)
        case = simulate_fracture(s, "none", rng=np.random.default_rng(0), voxel_mm=0.8)
        for t in (300.0, 770.0):
            bs = bone_surface(case.ct, t)
            c = bs.components[0]
            print(f"{name:22s} {t:5.0f} HU: area {100 * (c.area_mm2 / s.mesh.area - 1):+6.2f}%"
                  f"  volume {100 * (c.volume_mm3 / s.mesh.volume - 1):+6.2f}%")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--surface", action="store_true", help="surface accuracy only")
    ap.add_argument("--out")
    ap.add_argument("--quick", action="store_true", help="every fifth case only")
    ap.add_argument("--crop", type=float, default=40.0,
                    help="shaft kept around the fracture (mm); 0: the whole femur")
    ap.add_argument("--only", help="comma-separated case numbers to run "
                                   "(0-29; 30-35 with --noisy-wedges)")
    ap.add_argument("--noisy-wedges", action="store_true",
                    help="add the 6 wedge cases at 60 HU noise (cases 30-35)")
    args = ap.parse_args()
    if args.surface:
        surface_accuracy()
        return
    if not args.out:
        ap.error("--out is required")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    surfaces, landmarks = {}, {}
    rows = []
    todo = list(enumerate(cases(False, args.noisy_wedges)))
    if args.quick:
        todo = todo[::5]
    if args.only:
        keep = {int(x) for x in args.only.split(",")}
        todo = [t for t in todo if t[0] in keep]
    for i, (name, fracture, disp, noise) in tqdm(todo, desc="cases", unit="case"):
        if name not in surfaces:
            surfaces[name] = Surface.load(FEMURS / name)
            landmarks[name] = detect_landmarks(surfaces[name])
        case = simulate_fracture(surfaces[name], fracture, disp, rng=np.random.default_rng(i),
                                 voxel_mm=0.8, crop_mm=args.crop or None, noise_hu=noise,
                                 landmarks=landmarks[name])
        for method, coarse in (("ndt+icp", True), ("icp", False)):
            t0 = time.perf_counter()
            try:
                red = reduce_fracture(case.ct, coarse=coarse)
                e_mm, e_deg = reduction_errors(red.transform, case.reduction, red.distal_points)
                flag, depth, err = red.flagged, red.interpenetration_mm, ""
                reg_s = red.times_s["registration"]
                accepted, reasons = red.accepted, "; ".join(red.verdict.reasons)
                w_mm = w_deg = float("nan")
                if red.wedge is not None:
                    truth_w = case.info.get("wedge_reduction")
                    if truth_w is None:  # a wedge the simulation never made: not a success
                        w_mm = w_deg = float("inf")
                        err = "the planner found a wedge in a two-fragment case"
                    else:
                        w_mm, w_deg = reduction_errors(red.wedge.transform,
                                                       np.asarray(truth_w), red.wedge.points)
            except Exception as exc:  # a refused case is an outcome of the trial
                e_mm = e_deg = depth = reg_s = w_mm = w_deg = float("nan")
                flag, err = True, f"{type(exc).__name__}: {exc}"
                accepted, reasons = False, "refused"
            # a planned wedge must be within the bounds too (NaN: no wedge was planned)
            ok = bool(e_mm <= SUCCESS_MM and e_deg <= SUCCESS_DEG
                      and not (w_mm > SUCCESS_MM or w_deg > SUCCESS_DEG))
            rows.append(dict(case=i, femur=name.split(".")[0], fracture=fracture, displacement=disp,
                             noise_hu=noise, method=method,
                             translation_mm=case.info["translation_mm"],
                             rotation_deg=case.info["rotation_deg"], error_mm=e_mm,
                             error_deg=e_deg, wedge_error_mm=w_mm, wedge_error_deg=w_deg,
                             success=ok, flagged=flag, accepted=accepted,
                             silently_wrong=bool(accepted and not ok),
                             interpenetration_mm=depth,
                             registration_s=reg_s, total_s=time.perf_counter() - t0,
                             reasons=reasons, error=err))
    df = pd.DataFrame(rows)
    df.to_csv(out / "ct_reduction.csv", index=False)
    pd.set_option("display.width", 200)
    print(df.drop(columns=["error", "reasons"]).round(3).to_string(index=False))
    print(f"\nsuccess: error <= {SUCCESS_MM} mm and <= {SUCCESS_DEG} deg")
    g = df.groupby(["method", "displacement"])
    summary = g.agg(cases=("success", "size"), success_rate=("success", "mean"),
                    mean_error_mm=("error_mm", "mean"), median_error_mm=("error_mm", "median"),
                    mean_error_deg=("error_deg", "mean"),
                    median_error_deg=("error_deg", "median"),
                    flagged=("flagged", "mean"), accepted=("accepted", "mean"),
                    silently_wrong=("silently_wrong", "sum"),
                    registration_s=("registration_s", "median"),
                    total_s=("total_s", "median"))
    print(summary.round(3).to_string())
    print("\nby fracture (ndt+icp):")
    print(df[df.method == "ndt+icp"].groupby(["fracture", "displacement"]).agg(
        success_rate=("success", "mean"), mean_error_mm=("error_mm", "mean"),
        mean_error_deg=("error_deg", "mean")).round(3).to_string())
    ok = df[df.success]
    print("\nsuccessful cases only:")
    print(ok.groupby(["method", "displacement"]).agg(
        n=("success", "size"), mean_error_mm=("error_mm", "mean"),
        mean_error_deg=("error_deg", "mean")).round(3).to_string())


if __name__ == "__main__":
    main()
