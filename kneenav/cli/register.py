"""``kneenav register``: register digitized points to an atlas by the method, with a verdict."""

from __future__ import annotations

import argparse
import time

import numpy as np

from ..errors import KneenavError
from ..io import output_file, read_json, read_points, read_text, write_json_atomic
from ..registration import RegistrationResult
from ..transforms import as_transform

#: exit status of a registration that ran but was rejected by the verdict
REJECTED_STATUS = 1


def add_parser(sub) -> None:
    p = sub.add_parser(
        "register",
        help="register digitized points to an atlas (rigid ICP, then affine ICP) with a verdict",
        description="Register N x 3 digitized points (CSV or whitespace text, mm) to a femur "
        "atlas surface by the method: a start pose from the digitized landmarks (--landmarks) "
        "or given (--init), rigid ICP, the basin check, affine ICP, and a verdict. The result "
        "maps the points into the coordinates of the atlas as shipped. Exit status 0: "
        f"accepted; {REJECTED_STATUS}: ran but rejected (reasons printed); 2: a user mistake.",
    )
    p.add_argument("points", help="points file: x,y,z per line, mm")
    p.add_argument("--atlas", help="atlas mesh (STL/PLY/OBJ/OFF, mm) with a <stem>.landmarks.json "
                   "beside it or detected landmarks; default: the embedded atlas")
    p.add_argument("--landmarks", metavar="L.json",
                   help="the patient's landmarks in the points' frame (JSON/CSV/.mrk.json): "
                   "the method's initial alignment starts from them")
    p.add_argument("--side", choices=("left", "right"),
                   help="the patient's side (checked against --landmarks and their geometry)")
    p.add_argument("--init", help="start pose instead (patient -> atlas): a JSON 4 x 4 list, a "
                   "kneenav result JSON, an ITK transform (.tfm/.h5/.mat, e.g. saved by 3D "
                   "Slicer: the file's transform, Slicer's 'from parent' when the atlas model was "
                   "moved onto the patient under it) or a text file of 16 numbers (4 x 4)")
    p.add_argument("--model", choices=("rigid", "affine"), default="affine")
    p.add_argument("--out", help="write the method result (verdict, stages, transform) as JSON")
    p.add_argument("--trim", type=float, default=None, metavar="FRACTION",
                   help="keep only this fraction of closest pairs (robust; off by default)")
    p.add_argument("--max-distance", type=float, default=None, metavar="MM",
                   help="reject pairs farther apart than this (off by default)")
    p.add_argument("--plot", metavar="P.png", help="draw the atlas with the points coloured by "
                   "residual (anterior, lateral, distal views) and a per-region bar chart")
    p.set_defaults(func=run)


def read_init(path) -> np.ndarray:
    """A start pose (patient -> atlas) from JSON, an ITK transform file or 4 x 4 text."""
    name = str(path).lower()
    if name.endswith((".tfm", ".h5", ".hdf5", ".mat")) or (
            not name.endswith(".json") and read_text(path, "--init file").lstrip()
            .startswith("#Insight Transform File")):
        from ..navigation.slicer_files import read_itk_transform

        return read_itk_transform(path)
    if not name.endswith(".json"):
        text = read_text(path, "--init file").replace(",", " ").replace(";", " ")
        try:
            v = [float(x) for ln in text.splitlines() for x in ln.split("#")[0].split()]
        except ValueError:
            raise KneenavError(f"{path}: a 4 x 4 text file holds 16 numbers (mm), row by "
                               "row") from None
        if len(v) != 16:
            raise KneenavError(f"{path}: a 4 x 4 text file holds 16 numbers, got {len(v)}")
        return as_transform(np.reshape(v, (4, 4)), name=f"initial transform in {path}")
    obj = read_json(path)
    if isinstance(obj, dict):
        if "transform" not in obj:
            raise KneenavError(f"{path}: expected a 4 x 4 list or an object with 'transform'")
        obj = obj["transform"]
    return as_transform(obj, name=f"initial transform in {path}")


def _load_atlas(path):
    from ..atlas import load_atlas, load_default_atlas

    return load_atlas(path) if path else load_default_atlas()


def stage_rows(result: RegistrationResult) -> list[tuple]:
    stages = [result.rigid_stage, result] if result.rigid_stage is not None else [result]
    return [
        (r.model, r.rms, r.iterations, r.converged, r.time_s * 1e3,
         " ".join(f"{s:.4f}" for s in r.update_scales), " ".join(f"{s:.4f}" for s in r.scales))
        for r in stages
    ]


def print_stage_table(result: RegistrationResult, out=print) -> None:
    out(f"{'stage':<8}{'RMS mm':>9}{'iter':>6}{'conv':>6}{'time ms':>9}  "
        f"{'scales of this stage':<24}{'scales of the whole transform':<30}")
    for model, rms, it, conv, ms, step, total in stage_rows(result):
        out(f"{model:<8}{rms:>9.3f}{it:>6d}{('yes' if conv else 'NO'):>6}{ms:>9.1f}  "
            f"{step:<24}{total:<30}")
    last = result
    out(f"affine shear (largest off-diagonal of the stretch): {last.max_shear:.4f}"
        if last.model == "affine" else "rigid: rotation and translation only")


def print_method(m, out=print) -> None:
    """The stages, the basin check and the verdict of a :class:`kneenav.method.MethodResult`."""
    print_stage_table(m.registration, out)
    for s in m.stages:
        if s.status != "done":
            out(f"{s.name} stage {s.status.upper()}: {s.reason}")
    if m.basin is not None:
        b = m.basin
        tried = ", ".join(f"{n} {r:.2f}" for n, r in zip(b.restarts, b.restart_rms_mm,
                                                         strict=True))
        out(f"basin check: primary {b.primary_rms_mm:.2f} mm; restarts {tried or 'none'}; "
            + (f"switched to {b.best}" if b.switched else "kept the primary minimum"))
    out(f"start: {m.start_source}" + (" (patient mirrored onto the atlas)" if m.mirrored else ""))
    out(f"verdict: {m.verdict.summary()}")


def run(args: argparse.Namespace) -> int:
    from ..anatomy.files import read_landmarks
    from ..method import check_side, run_method

    if args.out:
        output_file(args.out, "--out")
        if not args.out.lower().endswith(".json"):
            raise KneenavError(f"--out {args.out} must be a .json file")
    if args.plot:
        from ..anatomy.plot import plot_path

        plot_path(args.plot)
    if args.landmarks and args.init:
        raise KneenavError("give --landmarks or --init, not both")
    if args.trim is not None and not 0 < args.trim <= 1:
        raise KneenavError(f"--trim is the fraction of closest pairs kept, 0 < FRACTION <= 1 "
                           f"(e.g. 0.9), got {args.trim}")
    if args.max_distance is not None and not args.max_distance > 0:
        raise KneenavError(f"--max-distance must be a distance > 0 mm, got {args.max_distance}")
    pts = read_points(args.points)
    atlas = _load_atlas(args.atlas)
    lm = None
    if args.landmarks:
        lm = read_landmarks(args.landmarks)
        if args.side and lm.side != args.side:
            raise KneenavError(f"{args.landmarks} holds {lm.side} landmarks but --side is "
                               f"{args.side}; fix one of them")
        check_side(lm, f"landmarks in {args.landmarks}")
    elif args.side:
        raise KneenavError("--side needs --landmarks (the side of the digitized landmarks)")
    init = read_init(args.init) if args.init else None
    t0 = time.perf_counter()
    # a points file carries no regions: each point takes the atlas region where the
    # registration puts it, so a partial digitization is rejected for its missing regions
    m = run_method(pts, atlas, landmarks=lm, init=init, model=args.model, labels="infer",
                   trim_fraction=args.trim, max_distance_mm=args.max_distance)
    print(f"{len(pts)} points -> {atlas.name}  ({time.perf_counter() - t0:.3f} s); regions "
          "inferred from where the registration puts each point")
    print_method(m)
    if args.out:
        write_json_atomic(args.out, m.to_dict())
        print(f"wrote {args.out}")
    if args.plot:
        from ..navigation.residual_plot import plot_residuals

        verdict = "accepted" if m.accepted else "REJECTED"
        plot_residuals(pts, m.patient_to_atlas, atlas, args.plot,
                       title=f"kneenav register ({verdict})")
        print(f"wrote {args.plot}")
    return 0 if m.accepted else REJECTED_STATUS
