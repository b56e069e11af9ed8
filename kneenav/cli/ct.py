"""``kneenav ct mesh|simulate|reduce``: CT bone surfaces, synthetic fractures, reductions."""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import KneenavError

#: exit status of ``kneenav ct reduce`` when the plan was made but its verdict rejects it
REJECTED_STATUS = 1
#: what ``kneenav ct reduce`` writes for a wedge (removed from --out when a plan has none)
WEDGE_FILES = ("wedge_reduction.tfm", "wedge_scanned.stl", "wedge_reduced.stl")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "ct", help="CT: bone surfaces, synthetic fractured CTs, planned fracture reductions",
        description="From a CT scan (NIfTI, NRRD, MetaImage or a DICOM folder; patient "
        "coordinates LPS, mm, HU) to bone surfaces and a planned shaft-fracture reduction.")
    sub = p.add_subparsers(dest="ct_command", metavar="ACTION")

    m = sub.add_parser("mesh", help="marching-cubes bone surface of a CT (STL/PLY)")
    m.add_argument("ct", help="CT file or DICOM series folder")
    m.add_argument("--threshold", type=float, nargs="+", default=[300.0], metavar="HU",
                   help="bone threshold(s) in HU, combined by union (default 300)")
    m.add_argument("--smooth", type=float, metavar="MM", help="Gaussian smoothing first (mm)")
    m.add_argument("--format", choices=("stl", "ply"), default="stl")
    m.add_argument("--out", required=True, help="output folder")
    m.set_defaults(func=run_mesh)

    s = sub.add_parser("simulate", help="synthetic fractured CT of a femur mesh with truth")
    s.add_argument("femur", help="whole-femur mesh (STL/PLY), mm")
    s.add_argument("--fracture", choices=("oblique", "transverse", "wedge"), default="oblique")
    s.add_argument("--displacement", choices=("small", "large"), default="small")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--voxel", type=float, default=0.8, metavar="MM", help="voxel size (0.8)")
    s.add_argument("--crop", type=float, metavar="MM",
                   help="keep only the shaft within this distance of the fracture (0 or "
                   "absent: the whole femur)")
    s.add_argument("--full-size", action="store_true",
                   help="a 512 x 512 x 637 scan grid, like a clinical CT")
    s.add_argument("--noise", type=float, default=20.0, metavar="HU")
    s.add_argument("--out", required=True, help="output folder")
    s.set_defaults(func=run_simulate)

    r = sub.add_parser(
        "reduce", help="plan the reduction of a shaft fracture, with a verdict",
        description="Plan the reduction of the distal fragment onto the proximal one (and of "
        "a wedge, a third main fragment, between them: wedge_*.stl, 'wedge' in "
        "reduction.json). Exit "
        f"status 0: plan accepted; {REJECTED_STATUS}: planned but rejected by the verdict "
        "(reasons printed; the files are written for inspection); 2: a user mistake.")
    r.add_argument("ct", help="CT file or DICOM series folder")
    r.add_argument("--threshold", type=float, default=None, metavar="HU",
                   help="fragment surface iso-level (default 700: between soft tissue and "
                   "cortex)")
    r.add_argument("--frame", choices=("patient", "anatomical"), default="patient",
                   help="axes of the robot parameters")
    r.add_argument("--no-ndt", action="store_true", help="point-to-plane ICP alone")
    r.add_argument("--max-rms", type=float, metavar="MM",
                   help="reject a plan whose fracture surfaces fit with a larger RMS "
                   "(default 0.65)")
    r.add_argument("--min-overlap", type=float, metavar="FRACTION",
                   help="reject a plan where the better-meeting of the two main fracture "
                   "surfaces, or either face of a wedge, meets its neighbour on less than this "
                   "share (default 0.60)")
    r.add_argument("--truth", help="truth.json of a simulated case: print the error")
    r.add_argument("--to-atlas", action="store_true",
                   help="for comminuted fractures: reduce the distal fragment to an intact "
                   "femur atlas (the fracture malalignment's pipeline) instead of onto the "
                   "proximal fracture surface; needs --side")
    r.add_argument("--atlas", metavar="MESH",
                   help="with --to-atlas: intact femur mesh (default: embedded LHDL femur)")
    r.add_argument("--side", choices=("left", "right"), help="with --to-atlas: the femur's side")
    r.add_argument("--out", required=True, help="output folder")
    r.set_defaults(func=run_reduce)
    p.set_defaults(func=lambda a: p.print_help() or 2)


def _out(path) -> Path:
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise KneenavError(f"--out {p} is a file; give a folder")
    p.mkdir(parents=True, exist_ok=True)
    return p


def run_mesh(args: argparse.Namespace) -> int:
    from ..ct import bone_surface, write_mesh
    from ..volume import read_volume

    out = _out(args.out)
    t0 = time.perf_counter()
    vol = read_volume(args.ct)
    t1 = time.perf_counter()
    bs = bone_surface(vol, args.threshold, smooth_sigma_mm=args.smooth)
    t2 = time.perf_counter()
    path = write_mesh(bs.mesh, out / f"bone.{args.format}")
    print(f"{args.ct}: {vol.shape_xyz[0]} x {vol.shape_xyz[1]} x {vol.shape_xyz[2]} voxels, "
          f"spacing {np.round(vol.spacing, 4).tolist()} mm")
    print(f"threshold(s) {list(bs.thresholds_hu)} HU: {len(bs.components)} piece(s), "
          f"{bs.removed_specks} speck(s) removed")
    for i, c in enumerate(bs.components, 1):
        print(f"  piece {i}: area {c.area_mm2:10.1f} mm^2   volume {c.volume_mm3:12.1f} mm^3")
    print(f"times: read {t1 - t0:.2f} s, surface {t2 - t1:.2f} s; written {path}")
    return 0


def run_simulate(args: argparse.Namespace) -> int:
    from ..ct.simulate import simulate_fracture
    from ..io import write_json_atomic
    from ..surface import Surface
    from ..volume import write_volume

    for opt, value, ok, what in (
            ("--voxel", args.voxel, args.voxel > 0, "a positive voxel size in mm"),
            ("--crop", args.crop, args.crop is None or args.crop >= 0,
             "a distance in mm >= 0 (0: the whole femur, no crop)"),
            ("--noise", args.noise, args.noise >= 0, "a noise SD in HU >= 0")):
        if not (ok and (value is None or np.isfinite(value))):
            raise KneenavError(f"{opt} {value} is not valid: give {what}")
    out = _out(args.out)
    surface = Surface.load(args.femur)
    t0 = time.perf_counter()
    case = simulate_fracture(surface, args.fracture, args.displacement,
                             rng=np.random.default_rng(args.seed), voxel_mm=args.voxel,
                             crop_mm=args.crop or None, noise_hu=args.noise,
                             shape=(512, 512, 637) if args.full_size else None)
    write_volume(case.ct, out / "ct.nii.gz")
    write_volume(case.labels, out / "labels.nii.gz")
    truth = {**case.truth_dict(), "femur": str(args.femur), "seed": args.seed}
    write_json_atomic(out / "truth.json", truth)
    print(f"{args.fracture} fracture, {args.displacement} displacement "
          f"({case.info['translation_mm']:.1f} mm, {case.info['rotation_deg']:.1f} deg): "
          f"CT {case.ct.shape_xyz} voxels of {args.voxel} mm in {time.perf_counter() - t0:.1f} s")
    print(f"written {out / 'ct.nii.gz'}, {out / 'labels.nii.gz'}, {out / 'truth.json'}")
    return 0


def write_itk_transform(T: np.ndarray, path) -> Path:
    """ITK .tfm of a reduction for 3D Slicer (LPS; ITK files hold the inverse, resampling
    direction, so Slicer moves a model under it by T itself)."""
    import SimpleITK as sitk

    from ..transforms import invert

    Ti = invert(T)
    tf = sitk.AffineTransform(3)
    tf.SetMatrix(tuple(Ti[:3, :3].ravel()))
    tf.SetTranslation(tuple(Ti[:3, 3]))
    sitk.WriteTransform(tf, str(path))
    return Path(path)


def run_reduce(args: argparse.Namespace) -> int:
    from tqdm.auto import tqdm

    from ..ct import write_mesh
    from ..fracture.reduction import REDUCTION_THRESHOLD_HU, reduce_fracture, reduction_errors
    from ..fracture.reduction_plot import plot_reduction
    from ..fracture.reduction_verdict import DEFAULT_REDUCTION_POLICY
    from ..io import read_json, write_json_atomic
    from ..volume import read_volume

    policy = DEFAULT_REDUCTION_POLICY
    if args.max_rms is not None:
        if not (np.isfinite(args.max_rms) and args.max_rms > 0):
            raise KneenavError("--max-rms must be a positive distance in mm")
        policy = replace(policy, max_rms_mm=args.max_rms)
    if args.min_overlap is not None:
        if not 0 <= args.min_overlap <= 1:
            raise KneenavError("--min-overlap must be a fraction between 0 and 1")
        policy = replace(policy, min_overlap=args.min_overlap)
    threshold = REDUCTION_THRESHOLD_HU if args.threshold is None else args.threshold
    if not (np.isfinite(threshold) and -1024 <= threshold <= 4000):
        raise KneenavError(
            f"--threshold {args.threshold} is not a bone iso-level: give HU between -1024 "
            f"and 4000 (default {REDUCTION_THRESHOLD_HU:g}, the level the study measured)")
    if args.to_atlas:
        bad = [o for o, v in (("--no-ndt", args.no_ndt), ("--max-rms", args.max_rms),
                              ("--min-overlap", args.min_overlap)) if v]
        if bad or args.side is None:
            raise KneenavError("--to-atlas needs --side left|right" if not bad else
                               f"{', '.join(bad)} apply to the fracture-surface reduction, "
                               "not to --to-atlas")
    elif args.atlas or args.side:
        raise KneenavError("--atlas and --side apply only with --to-atlas")
    out = _out(args.out)
    truth = None
    if args.truth:
        truth = read_json(args.truth)
        if not isinstance(truth, dict) or "transform" not in truth:
            raise KneenavError(f"{args.truth} has no 'transform'; give a kneenav truth.json")
    if args.to_atlas:
        return _reduce_to_atlas(args, out, truth, threshold)
    t0 = time.perf_counter()
    vol = read_volume(args.ct)
    t_read = time.perf_counter() - t0
    bar = tqdm(total=5, desc="read", unit="stage", dynamic_ncols=True, initial=0)

    def progress(stage):
        bar.update(1)
        bar.set_description(stage)

    red = reduce_fracture(vol, threshold_hu=threshold,
                          coarse=not args.no_ndt, frame=args.frame, policy=policy,
                          progress=progress)
    bar.update(1)
    bar.set_description("written")
    d = {**red.to_dict(), "ct": str(args.ct), "frame": args.frame,
         "times_s": {"read": t_read, **red.times_s}}
    write_json_atomic(out / "reduction.json", d)
    write_itk_transform(red.transform, out / "reduction.tfm")
    write_mesh(red.meshes[red.proximal], out / "proximal.stl")
    write_mesh(red.meshes[red.distal], out / "distal_scanned.stl")
    reduced = red.meshes[red.distal].copy()
    reduced.apply_transform(red.transform)
    write_mesh(reduced, out / "distal_reduced.stl")
    written = "reduction.tfm, proximal.stl, distal_scanned.stl, distal_reduced.stl"
    if red.wedge is not None:
        write_itk_transform(red.wedge.transform, out / "wedge_reduction.tfm")
        write_mesh(red.meshes[red.wedge.label], out / "wedge_scanned.stl")
        w = red.meshes[red.wedge.label].copy()
        w.apply_transform(red.wedge.transform)
        write_mesh(w, out / "wedge_reduced.stl")
        written += ", " + ", ".join(WEDGE_FILES)
    else:  # a wedge plan's files from an earlier run in this folder would contradict this one
        for name in WEDGE_FILES:
            (out / name).unlink(missing_ok=True)
    plot_reduction(red, out / "before_after.png")
    bar.close()
    p = red.robot
    print(f"robot parameters ({args.frame} frame, about the distal fracture centre): "
          f"alpha {p.alpha:.2f}, beta {p.beta:.2f}, gamma {p.gamma:.2f} deg; "
          f"tx {p.tx:.2f}, ty {p.ty:.2f}, tz {p.tz:.2f} mm")
    print(f"interpenetration {red.interpenetration_mm:.2f} mm (deepest vertex "
          f"{red.deepest_mm:.2f}), gap {red.gap_mm:.2f} mm"
          + ("  FLAG: fragments overlap > 0.5 mm" if red.flagged else ""))
    print(f"fit: symmetric RMS {red.verdict.rms_mm:.2f} mm, fracture surfaces meeting "
          f"{100 * red.fit.best.refinement.distal_fraction:.0f}% (distal) / "
          f"{100 * red.fit.best.refinement.proximal_fraction:.0f}% (proximal), start "
          f"{red.fit.best.start} of {len(red.fit.candidates)}")
    print("times: " + ", ".join(f"{k} {v:.2f} s" for k, v in d["times_s"].items())
          + f"; total {sum(d['times_s'].values()):.2f} s")
    if red.wedge is not None:
        w, q = red.wedge, red.wedge_robot
        print(f"wedge (fragment {w.label}): alpha {q.alpha:.2f}, beta {q.beta:.2f}, gamma "
              f"{q.gamma:.2f} deg; tx {q.tx:.2f}, ty {q.ty:.2f}, tz {q.tz:.2f} mm (about its "
              f"fracture centre); faces meeting {100 * w.proximal_meeting:.0f}% (proximal) / "
              f"{100 * w.distal_meeting:.0f}% (distal)")
    if truth is not None:
        e_mm, e_deg = reduction_errors(red.transform, np.asarray(truth["transform"], float),
                                       red.distal_points)
        print(f"error vs truth: {e_mm:.3f} mm (fracture-surface points, mean), {e_deg:.3f} deg")
        if red.wedge is not None and "wedge_reduction" in truth:
            e_mm, e_deg = reduction_errors(red.wedge.transform,
                                           np.asarray(truth["wedge_reduction"], float),
                                           red.wedge.points)
            print(f"wedge error vs truth: {e_mm:.3f} mm, {e_deg:.3f} deg")
    print(f"written {out / 'reduction.json'}, {written}, before_after.png")
    print(f"verdict: {red.verdict.summary()}")
    return 0 if red.accepted else REJECTED_STATUS


def _reduce_to_atlas(args: argparse.Namespace, out: Path, truth, threshold: float) -> int:
    from ..atlas import load_atlas, load_default_atlas
    from ..ct import write_mesh
    from ..fracture.atlas_reduction import reduce_to_atlas
    from ..fracture.plot import plot_reduction
    from ..fracture.reduction import reduction_errors
    from ..io import write_json_atomic
    from ..volume import read_volume

    t0 = time.perf_counter()
    vol = read_volume(args.ct)
    atlas = load_atlas(args.atlas) if args.atlas else load_default_atlas()
    red = reduce_to_atlas(vol, args.side, atlas, threshold_hu=threshold, frame=args.frame)
    d = {**red.to_dict(), "ct": str(args.ct), "frame": args.frame,
         "times_s": {"total": time.perf_counter() - t0}}
    write_json_atomic(out / "reduction.json", d)
    write_itk_transform(red.transform, out / "reduction.tfm")
    pieces = red.measurement.pieces
    write_mesh(pieces.proximal, out / "proximal.stl")
    write_mesh(pieces.distal, out / "distal_scanned.stl")
    reduced = pieces.distal.copy()
    reduced.apply_transform(red.transform)
    write_mesh(reduced, out / "distal_reduced.stl")
    for name in WEDGE_FILES:  # no wedge plan here: older files would contradict this one
        (out / name).unlink(missing_ok=True)
    plot_reduction(pieces.proximal, pieces.distal, list(pieces.comminution),
                   red.measurement.result, out / "before_after.png")
    r, p = red.measurement.result, red.robot
    print(f"atlas {r.atlas}: fragments {red.proximal} (proximal), {red.distal} (distal), "
          f"comminution {list(red.comminution) or 'none'}; proximal RMS "
          f"{r.proximal_rms_mm:.2f} mm, distal RMS {r.distal_rms_mm:.2f} mm")
    print(f"robot parameters ({args.frame} frame, about the distal full section's centre): "
          f"alpha {p.alpha:.2f}, beta {p.beta:.2f}, gamma {p.gamma:.2f} deg; "
          f"tx {p.tx:.2f}, ty {p.ty:.2f}, tz {p.tz:.2f} mm")
    a = red.after
    state = f"interpenetration {a.depth_mm:.2f} mm" if a.overlap else "no overlap"
    print(f"after reduction: {state}, gap {a.gap_mm:.2f} mm; distal axial position from the "
          f"{red.axial_from}")
    if truth is not None:
        e_mm, e_deg = reduction_errors(red.transform, np.asarray(truth["transform"], float),
                                       red.distal_points())
        print(f"error vs truth: {e_mm:.3f} mm (distal points within 20 mm of the pivot, "
              f"mean), {e_deg:.3f} deg")
    print(f"written {out / 'reduction.json'}, reduction.tfm, proximal.stl, "
          "distal_scanned.stl, distal_reduced.stl, before_after.png")
    print(f"verdict: {red.summary()}")
    return 0 if red.accepted else REJECTED_STATUS
