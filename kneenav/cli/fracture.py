"""``kneenav fracture simulate|malalignment``: virtual fractures and their 6-DOF malalignment."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ..errors import KneenavError
from ..io import read_json, write_json_atomic

#: exit status of a measurement whose verdict names DOFs that cannot be trusted
REJECTED_STATUS = 1


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "fracture",
        help="femoral shaft fractures: simulate one, or measure the distal malalignment",
        description="Femoral shaft fractures (Crookshank et al. 2014, fully automatic).",
    )
    sub = p.add_subparsers(dest="fracture_command", metavar="ACTION")
    s = sub.add_parser("simulate", help="cut a virtual comminuted fracture with known truth",
                       description="Osteotomy between two cut planes of an intact femur, the "
                       "comminution kept, the distal fragment displaced by a known "
                       "malalignment (Table I ranges); writes the pieces and truth.json.")
    s.add_argument("femur", help="intact femur mesh (STL/PLY/OBJ, mm)")
    s.add_argument("--gap", type=float, default=None, metavar="MM",
                   help="removed length along the shaft, 7.5-76 mm (default: drawn)")
    s.add_argument("--oblique", type=float, default=None, metavar="DEG",
                   help="tilt of the cut planes, 0 = transverse (default: drawn 0-30)")
    s.add_argument("--pieces", type=int, default=1, help="comminution pieces, 1-3")
    s.add_argument("--fov", type=float, default=None, metavar="MM",
                   help="crop the fragments to a scan this long around the fracture (305)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--format", choices=("ply", "stl"), default="ply")
    s.add_argument("--labels", action="store_true",
                   help="also write the pieces as one label volume, labels.nii.gz (proximal "
                   "1, distal 2, comminution 3, 4, ...)")
    s.add_argument("--voxel-size", type=float, default=0.8, metavar="MM",
                   help="voxel size of labels.nii.gz (default 0.8 mm)")
    s.add_argument("--out", required=True, help="output directory")
    s.set_defaults(func=run_simulate)

    m = sub.add_parser("malalignment", help="measure the distal fragment's 6-DOF malalignment",
                       description="Register an atlas to the proximal fragment (9 DOF) and the "
                       "distal fragment to the atlas (6 DOF), no manual step; print the six "
                       "signed DOF (+lateral, +anterior, +proximal, +extension, +varus, "
                       "+external) and leg length with pass/fail against the clinical "
                       "tolerances. Exit status 0: every DOF measured; 1: measured, but "
                       "the verdict names DOFs that cannot be trusted (printed as "
                       "'unreliable', with the reasons); 2: a user mistake.")
    m.add_argument("--proximal", help="proximal fragment mesh (closed, mm)")
    m.add_argument("--distal", help="distal fragment mesh (closed, mm)")
    m.add_argument("--comminution", nargs="*", default=None, metavar="MESH",
                   help="comminution piece meshes (closed, mm)")
    m.add_argument("--labels", metavar="VOL",
                   help="instead of meshes: one label volume (NIfTI/NRRD) holding the pieces")
    m.add_argument("--label-proximal", type=int, default=1, metavar="N",
                   help="label of the proximal fragment (default 1)")
    m.add_argument("--label-distal", type=int, default=2, metavar="N",
                   help="label of the distal fragment (default 2)")
    m.add_argument("--label-comminution", type=int, nargs="*", default=None, metavar="N",
                   help="labels of the comminution pieces (default: every other non-zero "
                   "label; none given: no comminution)")
    m.add_argument("--side", required=True, choices=("left", "right"))
    m.add_argument("--atlas", action="append", metavar="MESH",
                   help="intact femur atlas mesh (default: embedded LHDL CT femur); give it "
                   "several times to keep the atlas whose proximal fit is best (lowest RMS)")
    m.add_argument("--truth", help="a truth.json to score the measurement against")
    m.add_argument("--out", help="directory for malalignment.json and malalignment.png")
    m.set_defaults(func=run_malalignment)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def run_simulate(args: argparse.Namespace) -> int:
    from ..anatomy.detection import detect_landmarks
    from ..fracture.simulate import simulate_fracture
    from ..surface import Surface

    femur = Surface.load(args.femur)
    lm = detect_landmarks(femur)
    case = simulate_fracture(femur, lm, np.random.default_rng(args.seed), gap_mm=args.gap,
                             oblique_deg=args.oblique, comminution_pieces=args.pieces,
                             fov_mm=args.fov)
    out = case.save(args.out, fmt=args.format)
    if args.labels:
        path = case.save_labels(out, args.voxel_size)
        print(f"{path.name}: proximal 1, distal 2, comminution "
              f"{', '.join(str(3 + i) for i in range(len(case.comminution))) or 'none'} "
              f"({args.voxel_size:g} mm voxels)")
    t = case.truth
    print(f"{femur.name} ({t['side']}): gap {t['gap_mm']:.1f} mm, oblique {t['oblique_deg']:.1f}"
          f" deg, {t['comminution_pieces']} comminution piece(s), shortest visible fragment "
          f"{t['shortest_visible_mm']:.0f} mm")
    _table(t)
    print(f"pieces and truth.json written to {out}")
    return 0


def _table(values: dict, truth: dict | None = None, within: dict | None = None) -> None:
    from ..fracture.decompose import DOF, LABELS, TOLERANCES

    head = f"  {'DOF':40s} {'value':>9s} {'tolerance':>9s}"
    head += f" {'within':>7s}" if within is not None else ""
    head += f" {'truth':>9s} {'error':>8s}" if truth is not None else ""
    print(head)
    unreliable = set(values.get("unreliable", ()))
    for k in [*DOF, "leg_length_mm"]:
        value = "unreliable" if k in unreliable else f"{values[k]:9.2f}"
        row = f"  {LABELS[k]:40s} {value:>10s} {TOLERANCES[k]:8.1f}"
        if within is not None:
            w = within.get(k, "-")
            row += f" {'-' if w is None or w == '-' else ('yes' if w else 'NO'):>7s}"
        if truth is not None:
            err = "-" if k in unreliable else f"{values[k] - truth[k]:8.2f}"
            row += f" {truth[k]:9.2f} {err:>8s}"
        print(row)


def _check_truth(truth, path: str) -> None:
    """A truth file holds every DOF and the leg length as numbers (the simulator's
    truth.json): checked before the measurement, not after it."""
    from ..fracture.decompose import DOF

    keys = [*DOF, "leg_length_mm"]
    if not isinstance(truth, dict):
        raise KneenavError(f"the truth file {path} must hold a JSON object with "
                           f"{', '.join(keys)} (as `kneenav fracture simulate` writes), got a "
                           f"{type(truth).__name__}")
    bad = [k for k in keys if not isinstance(truth.get(k), (int, float))
           or isinstance(truth.get(k), bool) or not np.isfinite(truth[k])]
    if bad:
        raise KneenavError(f"the truth file {path} lacks a number for {', '.join(bad)} (as "
                           "`kneenav fracture simulate` writes it)")


def run_malalignment(args: argparse.Namespace) -> int:
    from ..atlas import load_atlas, load_default_atlas
    from ..fracture.atlas_agreement import with_agreement, with_side_agreement
    from ..fracture.atlas_choice import choose_atlas
    from ..fracture.malalignment import malalignment
    from ..fracture.plot import plot_reduction
    from ..io import read_mesh

    meshes = [a for a in ("proximal", "distal") if getattr(args, a)]
    if args.comminution is not None:
        meshes.append("comminution")
    if args.labels and meshes:
        raise KneenavError(f"give either --labels or meshes, not both (--labels with "
                           f"--{', --'.join(meshes)})")
    if not args.labels and len([m for m in meshes if m != "comminution"]) < 2:
        raise KneenavError("give --proximal and --distal meshes (and --comminution), or one "
                           "--labels volume")
    atlases = [load_atlas(a) for a in args.atlas] if args.atlas else [load_default_atlas()]
    truth = None
    if args.truth:
        try:
            truth = read_json(args.truth)
        except (OSError, ValueError) as exc:
            raise KneenavError(f"cannot read the truth file {args.truth}: {exc}") from None
        _check_truth(truth, args.truth)
    if args.labels:
        from ..fracture.labels import label_malalignment
        from ..volume import read_volume

        volume = read_volume(args.labels)
        lr, trials = choose_atlas(
            lambda atlas: label_malalignment(volume, args.side, atlas,
                                             proximal=args.label_proximal,
                                             distal=args.label_distal,
                                             comminution=args.label_comminution),
            atlases, rms=lambda lr: lr.result.proximal_rms_mm, agree=with_agreement,
            veto=with_side_agreement)
        r, d = lr.result, lr.as_dict()
        prox, dist, comm = lr.pieces.proximal, lr.pieces.distal, list(lr.pieces.comminution)
        print(f"labels {lr.pieces.labels}: {len(comm)} comminution piece(s), voxels "
              f"{' x '.join(f'{v:g}' for v in lr.pieces.volume.spacing)} mm")
    else:
        prox, dist = read_mesh(args.proximal), read_mesh(args.distal)
        comm = [read_mesh(c) for c in args.comminution or []]
        r, trials = choose_atlas(lambda atlas: malalignment(prox, dist, comm, args.side, atlas),
                                 atlases, agree=with_agreement, veto=with_side_agreement)
        d = r.as_dict()
    if len(atlases) > 1:
        d["atlas_choice"] = [t.to_dict() for t in trials]
        for t in trials:
            said = (f"proximal RMS {t.proximal_rms_mm:.3f} mm" if t.error is None
                    else f"failed: {t.error}")
            said += "" if t.accepted is None else (", accepted on its own" if t.accepted
                                                   else ", rejected")
            print(f"atlas {t.atlas}: {said}{'  <- kept' if t.atlas == r.atlas else ''}")
    print(f"atlas {r.atlas}{' (mirrored case)' if r.mirrored else ''}: proximal RMS "
          f"{r.proximal_rms_mm:.2f} mm (scales {' '.join(f'{v:.3f}' for v in r.scales)}), "
          f"distal RMS {r.distal_rms_mm:.2f} mm, {r.time_s:.1f} s")
    _table(d, truth, r.within_tolerance)
    if args.labels and "leg_length_mm" not in r.unreliable:
        print(f"leg length from voxel counts {d['leg_length_voxels_mm']:.2f} mm (comminution "
              f"{d['comminution_volume_voxels_mm3']:.0f} mm^3 / mean section "
              f"{np.mean(d['section_areas_voxels_mm2']):.0f} mm^2); from the meshes "
              f"{d['leg_length_mm']:.2f} mm (atlas profile), {d['leg_length_sections_mm']:.2f}"
              " mm (two sections)")
    sc = r.side_check
    if sc is None:
        print(f"side: {r.side} as given (no femoral head or condyles in view to check it by)")
    else:
        mirrored = ("no mirrored fit" if not np.isfinite(sc.mirrored_rms_mm)
                    else f"{sc.mirrored_rms_mm:.2f} mm mirrored")
        print(f"side: the {sc.end} fit the atlas at {sc.given_rms_mm:.2f} mm RMS as {r.side}, "
              f"{mirrored}" + (": WRONG SIDE?" if sc.other_side
                               else f": nothing says it is not {r.side}"))
    a = r.after_reduction
    state = f"INTERPENETRATING by {a.depth_mm:.1f} mm" if a.overlap else "no overlap"
    print(f"after reduction: {state}, gap {a.gap_mm:.1f} mm")
    if r.accepted:
        print("verdict: accepted, every DOF measured")
    else:
        print(f"verdict: REJECTED for {', '.join(r.unreliable)}:")
        for why in r.reasons:
            print(f"  - {why}")
    print("caution: research use only. With another person's atlas (or the contralateral "
          "femur), the measured DOFs had mean errors of 0.1-10.6 mm/deg per DOF on simulated "
          "cases (five study seeds, near-oracle synthetic patients included), and accepted "
          "answers were off by up to 16.7 deg in rotation, 14.8 deg in varus/valgus, 18.2 mm in "
          "x/y and 12.4 mm in z, outside their tolerances (flexion/extension up to 9.9 deg; "
          "README, 'Femoral shaft fractures'): "
          "the atlas's shape, which no verdict sees; the pass/fail column compares the "
          "estimate, not the truth, with the tolerances")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out / "malalignment.json", d)
        png = plot_reduction(prox, dist, comm, r, out / "malalignment.png")
        print(f"malalignment.json and {png.name} written to {out}")
    return 0 if r.accepted else REJECTED_STATUS
