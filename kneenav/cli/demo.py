"""``kneenav demo``: the main job on the embedded default atlas, end to end.

A surgeon digitizes ~500 points with a tracked stylus on the exposed distal femur of a
patient (the MRI-derived MC22 right femur: another person than the atlas, with the
staircase surface of MRI models); kneenav starts from the method's landmark-based initial
alignment, perturbed as in the sensitivity study (15 deg about a random axis through the
knee centre, 10 mm along it), registers rigid then affine to the atlas, and reports each
stage and the target registration error against the patient's own landmarks.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

#: where ``kneenav demo --navigation`` writes its 3D Slicer folder by default
DEMO_EXPORT = "kneenav-demo-slicer"


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="simulated navigation on the embedded default atlas",
                       description=__doc__.splitlines()[0])
    p.add_argument("--points", type=int, default=None,
                   help="digitized surface points (default 500; 1000 with --navigation)")
    p.add_argument("--noise", type=float, default=0.3, help="stylus noise SD, mm (default 0.3)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--navigation", action="store_true",
                   help="run the whole simulated surgery as in the OR: a simulated PlusServer "
                   "streams the tools to kneenav serve's tracker link, a client plays 3D Slicer")
    p.add_argument("--plot", metavar="P.png", help="draw the atlas with the points coloured by "
                   "residual and a per-region bar chart")
    p.add_argument("--export", metavar="DIR", help="with --navigation: the 3D Slicer folder of "
                   "the accepted registration, as kneenav export writes it (default "
                   f"{DEMO_EXPORT}; 'none': no folder)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.plot:
        from ..anatomy.plot import plot_path

        plot_path(args.plot)
    if args.navigation:
        from ..navigation.demo import run_navigation_demo

        export = DEMO_EXPORT if args.export is None else args.export
        return run_navigation_demo(seed=args.seed, plot=args.plot, points=args.points,
                                   noise_mm=args.noise,
                                   export=None if export.lower() == "none" else export)
    if args.export:
        from ..errors import KneenavError

        raise KneenavError("--export needs --navigation (use kneenav export for a "
                           "kneenav register result)")

    from ..anatomy import detect_landmarks
    from ..anatomy.regions import digitization_points
    from ..atlas import DEMO_PATIENT_MESH, data_path, load_default_atlas
    from ..evaluation import initial_alignment, tre
    from ..evaluation.tre import TRE_FIELDS, TRE_LABELS
    from ..method import run_method
    from ..surface import Surface
    from ..transforms import perturbation
    from .register import print_method

    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    atlas = load_default_atlas()
    atlas_lm = atlas.require_landmarks()
    patient = Surface.load(data_path(DEMO_PATIENT_MESH), name="MC22_femur_r (patient)")
    patient_lm = detect_landmarks(patient)
    print(f"atlas   {atlas.surface}  [{atlas_lm.side}]")
    print(f"patient {patient}  [{patient_lm.side}; landmarks detected automatically]")
    print(f"set-up {time.perf_counter() - t0:.2f} s")

    n = 500 if args.points is None else args.points
    if n < 1:
        from ..errors import KneenavError

        raise KneenavError(f"--points must be a positive number of points, got {n}")
    pts, labels = digitization_points(patient, patient_lm, n=n, noise_mm=args.noise, rng=rng,
                                      return_labels=True)
    print(f"\ndigitized {len(pts)} stylus points on the distal femur "
          f"(anterior, medial, lateral, patellar groove, posterior condyles; "
          f"{args.noise} mm noise)")
    init = initial_alignment(patient_lm, atlas_lm)
    # as the sensitivity study: rotate/translate about the knee centre after the alignment
    start = perturbation(rng, atlas_lm.knee_center, 15.0, 10.0) @ init
    print("start: landmark-based initial alignment (knee centre, mechanical and AP axes, "
          "AP/ML scaling), perturbed 15 deg about a random axis through the knee centre "
          "and 10 mm along it\n")

    m = run_method(pts, atlas, init=start, start_source="given", model="affine", labels=labels)
    result = m.registration
    print_method(m)
    print(f"total registration time {m.total_time_s * 1e3:.1f} ms (with the basin check)")

    print("\ntarget registration error (atlas estimate - patient truth, atlas frame)")
    rows = [("start", tre(patient_lm, start, atlas_lm)),
            ("rigid", tre(patient_lm, m.rigid.transform, atlas_lm))]
    if m.stages[-1].status == "done" and m.stages[-1].name == "affine":
        rows.append(("affine", tre(patient_lm, result.transform, atlas_lm)))
    print(f"  {'measurement':<44}" + "".join(f"{name:>9}" for name, _ in rows))
    for f in TRE_FIELDS:
        print(f"  {TRE_LABELS[f]:<44}" + "".join(f"{getattr(t, f):>9.2f}" for _, t in rows))
    if not m.accepted:
        print("the registration was REJECTED: no plan would be shown to the surgeon")
    if args.plot:
        from ..navigation.residual_plot import plot_residuals

        plot_residuals(pts, m.patient_to_atlas, atlas, args.plot,
                       title="kneenav demo" + ("" if m.accepted else " (REJECTED)"))
        print(f"wrote {args.plot}")
    return 0 if m.accepted else 1
