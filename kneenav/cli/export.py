"""``kneenav export``: an accepted registration as files 3D Slicer opens (a folder)."""

from __future__ import annotations

import argparse

import numpy as np

from ..errors import KneenavError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "export", help="write an accepted registration as 3D Slicer files (ITK .tfm/.h5, "
        "Markups, models)",
        description="Write an accepted registration as a folder 3D Slicer loads by drag and "
        "drop, everything in the patient frame (LPS, mm): PatientToAtlas.tfm and .h5 (ITK; the "
        "file maps patient points to the atlas, so Slicer's transform node moves an atlas-frame "
        "model onto the patient), AtlasModel.ply|stl|vtk (the atlas in the patient frame), "
        "DigitizedPoints.vtk (point scalars residual_mm), Landmarks.mrk.json, Axes.mrk.json "
        "(mechanical and AP axes) and ResectionPlane.mrk.json. A rejected registration is "
        "refused.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--result", metavar="M.json",
                     help="a 'kneenav register --out' result (needs --points)")
    src.add_argument("--session", metavar="FILE", help="a navigation session file")
    p.add_argument("--points", help="the registered points file (with --result)")
    p.add_argument("--atlas", metavar="MESH", help="atlas mesh (default: the embedded atlas)")
    p.add_argument("--mesh-format", choices=("ply", "stl", "vtk"), default="ply")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=run)


def _atlas(path):
    from ..atlas import load_atlas, load_default_atlas

    a = load_atlas(path) if path else load_default_atlas()
    a.require_landmarks()
    return a


def run(args: argparse.Namespace) -> int:
    from ..io import read_json, read_points
    from ..navigation.display import registration_scene, session_scene
    from ..navigation.slicer_files import write_slicer_folder
    from ..transforms import as_transform

    atlas = _atlas(args.atlas)
    if args.result:
        if not args.points:
            raise KneenavError("--result needs --points (the points that were registered)")
        d = read_json(args.result)
        if not isinstance(d, dict) or "transform" not in d or "verdict" not in d:
            raise KneenavError(f"{args.result} is not a 'kneenav register --out' result "
                               "(no transform and verdict)")
        v = d["verdict"] if isinstance(d["verdict"], dict) else {}
        if v.get("accepted") is not True:
            raise KneenavError(f"the registration in {args.result} was rejected ("
                               + "; ".join(map(str, v.get("reasons", ["no verdict"])))
                               + "): kneenav exports only accepted registrations")
        if d.get("atlas") not in (None, atlas.name):
            raise KneenavError(f"{args.result} was registered to atlas {d['atlas']!r}, not "
                               f"{atlas.name!r}: give that atlas with --atlas")
        T = as_transform(d["transform"], name=f"transform in {args.result}")
        scene = registration_scene(read_points(args.points), T, atlas)
        rms, said = float(np.sqrt(np.mean(scene.residual_mm**2))), v.get("rms_mm")
        if isinstance(said, (int, float)) and abs(rms - said) > 0.05 + 0.1 * said:
            raise KneenavError(f"the points in {args.points} lie {rms:.2f} mm RMS from the atlas "
                               f"under this transform, the result says {said:.2f} mm: give the "
                               "points that were registered")
    else:
        if args.points:
            raise KneenavError("--points goes with --result; a session holds its points")
        from ..navigation.session import NavigationSession

        with NavigationSession.open(args.session, atlas) as s:
            scene = session_scene(s)
    files = write_slicer_folder(scene, args.out, atlas.require_landmarks(), args.mesh_format)
    print(f"wrote {len(files)} files to {args.out}: " + ", ".join(f.name for f in files))
    print("PatientToAtlas.tfm maps patient points to the atlas (LPS); in Slicer its transform "
          "node moves the atlas mesh onto the patient. Every other file is already in the "
          "patient frame.")
    return 0
