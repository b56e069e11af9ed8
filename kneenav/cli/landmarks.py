"""``kneenav landmarks MESH``: detect femoral landmarks, print measurements, save/plot them."""

from __future__ import annotations

import argparse

from ..anatomy.detection import detect_landmarks, measurements
from ..surface import Surface


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "landmarks",
        help="detect femoral landmarks on a whole-femur mesh",
        description="Detect hip/knee centres, epicondyles, posterior condyles, trochlear "
        "groove, notch and the anatomic axis on a whole femur mesh (mm, any pose).",
    )
    p.add_argument("mesh", help="femur surface mesh (STL/PLY/OBJ/OFF), mm")
    p.add_argument("--side", choices=("left", "right"), help="expected side (checked)")
    p.add_argument("--out", help="write landmarks: .json, .csv or .mrk.json (3D Slicer)")
    p.add_argument("--plot", help="write a PNG with anterior, lateral and distal views")
    p.set_defaults(func=run)


def _neck_rows(surface, lm) -> list:
    """Neck-shaft angle and femoral version, or why the neck was not measured (the landmarks
    stand without it)."""
    from ..anatomy.neck import femoral_neck, femoral_version_deg
    from ..errors import KneenavError

    try:
        neck = femoral_neck(surface, lm)
        version = femoral_version_deg(surface, lm, neck)
    except KneenavError as exc:
        return [("femoral neck", f"not measured: {exc}")]
    return [("neck-shaft angle", f"{neck.neck_shaft_angle_deg:.1f} deg"),
            ("femoral version (anteversion +)", f"{version:.1f} deg")]


def run(args: argparse.Namespace) -> int:
    # check where the results go before the detection runs
    if args.out:
        from ..anatomy.files import landmark_format
        from ..io import output_file

        landmark_format(args.out)
        output_file(args.out, "--out")
    if args.plot:
        from ..anatomy.plot import plot_path

        plot_path(args.plot)
    surface = Surface.load(args.mesh)
    lm = detect_landmarks(surface, side=args.side)
    m = measurements(lm)
    rows = [
        ("side", lm.side),
        ("femoral head radius", f"{lm.info['head_radius_mm']:.1f} mm"),
        ("head sphere-fit residual (RMS)", f"{lm.info['head_fit_rms_mm']:.2f} mm"),
        ("mechanical axis length", f"{m['mechanical_axis_length_mm']:.1f} mm"),
        ("knee centre from", str(lm.info.get("knee_center_from", "-"))),
        ("distal ML width", f"{lm.ml_width_mm:.1f} mm"),
        ("distal AP depth", f"{lm.ap_depth_mm:.1f} mm"),
        ("epicondylar width", f"{m['epicondylar_width_mm']:.1f} mm"),
        ("mechanical-anatomic angle", f"{m['mechanical_anatomic_angle_deg']:.1f} deg"),
        ("AP axis vs epicondylar axis", f"{m['ap_vs_epicondylar_angle_deg']:.1f} deg"),
        ("posterior condylar angle", f"{m['posterior_condylar_angle_deg']:.1f} deg"),
        *_neck_rows(surface, lm),
    ]
    print(f"{surface.name}:")
    for k, v in rows:
        print(f"  {k:32s} {v}")
    if args.out:
        from ..anatomy.files import write_landmarks

        print(f"landmarks written to {write_landmarks(lm, args.out)}")
    if args.plot:
        from ..anatomy.plot import plot_landmarks

        print(f"plot written to {plot_landmarks(surface, lm, args.plot, title=surface.name)}")
    return 0
