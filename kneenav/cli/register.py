"""``kneenav register``: register digitized points (CSV/text, mm) to an atlas surface."""

from __future__ import annotations

import argparse
import time

import numpy as np

from ..errors import KneenavError
from ..io import read_json, read_points
from ..registration import RegistrationResult, register
from ..surface import Surface
from ..transforms import as_transform


def add_parser(sub) -> None:
    p = sub.add_parser(
        "register",
        help="register digitized points to an atlas (rigid ICP, then affine ICP)",
        description="Register N x 3 digitized points (CSV or whitespace text, mm) to a femur "
        "atlas surface. The result maps the points into atlas coordinates.",
    )
    p.add_argument("points", help="points file: x,y,z per line, mm")
    p.add_argument("--atlas", help="atlas mesh (STL/PLY/OBJ/OFF, mm); default: embedded atlas")
    p.add_argument("--init", help="start pose: JSON 4 x 4 list or a kneenav result JSON")
    p.add_argument("--model", choices=("rigid", "affine"), default="affine")
    p.add_argument("--out", help="write the RegistrationResult as JSON here")
    p.add_argument("--trim", type=float, default=None, metavar="FRACTION",
                   help="keep only this fraction of closest pairs (robust; off by default)")
    p.add_argument("--max-distance", type=float, default=None, metavar="MM",
                   help="reject pairs farther apart than this (off by default)")
    p.set_defaults(func=run)


def read_init(path) -> np.ndarray:
    obj = read_json(path)
    if isinstance(obj, dict):
        if "transform" not in obj:
            raise KneenavError(f"{path}: expected a 4 x 4 list or an object with 'transform'")
        obj = obj["transform"]
    return as_transform(obj, name=f"initial transform in {path}")


def _load_surface(path) -> Surface:
    if path:
        return Surface.load(path)
    from ..atlas import load_default_atlas

    return load_default_atlas().surface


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


def run(args: argparse.Namespace) -> int:
    pts = read_points(args.points)
    surface = _load_surface(args.atlas)
    init = read_init(args.init) if args.init else None
    t0 = time.perf_counter()
    result = register(pts, surface, init, model=args.model, trim_fraction=args.trim,
                      max_distance_mm=args.max_distance)
    print(f"{len(pts)} points -> {surface.name}  ({time.perf_counter() - t0:.3f} s)")
    print_stage_table(result)
    if not result.converged:
        print("warning: the last stage stopped at its iteration cap without converging")
    if args.out:
        result.to_json(args.out)
        print(f"wrote {args.out}")
    return 0
