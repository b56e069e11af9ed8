"""``kneenav calibrate stylus POSES``: the stylus tip offset from a pivoting recording."""

from __future__ import annotations

import argparse

from ..errors import KneenavError


def add_parser(sub) -> None:
    p = sub.add_parser("calibrate", help="calibrate an instrument (stylus tip by pivoting)",
                       description="Calibrate a tracked instrument.")
    what = p.add_subparsers(dest="instrument", metavar="INSTRUMENT")
    s = what.add_parser(
        "stylus", help="stylus tip offset and pivot point from pivoting poses",
        description="Least-squares pivot calibration of a stylus: the tip offset in the "
        "stylus marker's frame and the pivot point in the tracker frame, from stylus marker "
        "poses (marker -> tracker, mm) recorded while the tip rests in a divot and the "
        "stylus is tilted in a cone. POSES: JSON (a list of 4 x 4, or {\"poses\": [...]}) or "
        "text, one pose per line: 16 numbers (the 4 x 4 row by row) or 12 (its top 3 rows).")
    s.add_argument("poses", metavar="POSES")
    s.add_argument("--method", choices=("pivot", "sphere"), default="pivot",
                   help="pivot: the linear least-squares pivot (as the hip centre); sphere: "
                   "a sphere fitted to the marker positions")
    s.add_argument("--out", metavar="S.json", help="write the calibration as JSON")
    s.set_defaults(func=run)
    p.set_defaults(func=lambda args: _usage(p))


def _usage(p) -> int:
    p.print_help()
    return 2


def run(args: argparse.Namespace) -> int:
    from ..io import output_file, write_json_atomic
    from ..navigation.stylus import calibrate_stylus, read_poses

    if args.out:
        output_file(args.out, "--out")
        if not args.out.lower().endswith(".json"):
            raise KneenavError(f"--out {args.out} must be a .json file")
    c = calibrate_stylus(read_poses(args.poses), args.method)
    print(c.summary())
    print(f"max residual {c.max_residual_mm:.2f} mm, condition number {c.condition_number:.1f}")
    if args.out:
        write_json_atomic(args.out, c.to_dict())
        print(f"wrote {args.out}")
    return 0
