"""``kneenav study sensitivity|cohort|patient-atlas|fracture ... --out DIR``.

Every registration is appended to ``DIR/results.jsonl`` as it finishes; re-running the
same command continues an interrupted study. ``--scheduler tcp://host:8786`` sends the work
to a dask.distributed cluster instead of local processes. Against each atlas, patients that
are the atlas's own bone (or synthetic deformations of it) are left out and listed.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def _common(p: argparse.ArgumentParser, registration: bool = True) -> None:
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--atlas", type=Path, help="atlas mesh (default: the embedded LHDL atlas)")
    p.add_argument("--atlas-landmarks", type=Path, help="atlas landmark file")
    if registration:
        p.add_argument("--points", type=int, default=1000,
                       help="digitized points (default 1000)")
        p.add_argument("--all-vertices", action="store_true",
                       help="use every region vertex instead of --points samples (published)")
        p.add_argument("--tolerance", type=float, default=None,
                       help="ICP relative RMS tolerance")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=None, help="local processes (default: cores)")
    p.add_argument("--scheduler", default=None, help="dask.distributed scheduler ADDRESS")
    p.add_argument("--no-progress", action="store_true")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--manifest", type=Path, help="cohort CSV: id, mesh[, landmarks][, side]")
    src.add_argument("--synthetic", type=int, metavar="N",
                     help="use an N-femur synthetic cohort drawn with --seed (written to "
                     "OUT/cohort; reused only for the same N and seed)")
    p.add_argument("--femurs", type=Path, default=None,
                   help="folder of real femur meshes the --synthetic cohort derives from "
                   "(every mesh in it; default: $KNEENAV_FEMURS, else shared/data/femurs "
                   "beside the kneenav checkout)")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("study", help="TRE studies: sensitivity, cohort, patient-as-atlas")
    sub = p.add_subparsers(dest="study", metavar="STUDY", required=True)
    s = sub.add_parser("sensitivity", help="100-trial initial-pose sensitivity study (Table 1)")
    _common(s)
    s.add_argument("--trials", type=int, default=100)
    s.add_argument("--rotation-deg", type=float, default=15.0)
    s.add_argument("--translation-mm", type=float, default=10.0)
    s.set_defaults(func=run)
    c = sub.add_parser("cohort", help="register a cohort to the atlas (Figure 2)")
    _common(c)
    c.set_defaults(func=run)
    a = sub.add_parser("patient-atlas", help="patient k as the atlas vs the default atlas")
    _common(a)
    a.add_argument("--patient", required=True, help="id of the patient used as atlas")
    a.set_defaults(func=run)
    f = sub.add_parser("fracture", help="virtual femoral shaft fractures: 6-DOF malalignment "
                       "error per DOF (Crookshank et al. 2014, automatic)")
    _common(f, registration=False)
    f.add_argument("--configurations", type=int, default=3,
                   help="fracture configurations per femur, 1-3 (default 3)")
    f.set_defaults(func=run)


def _atlas(args):
    from ..atlas import load_atlas, load_default_atlas
    from ..errors import KneenavError

    atlas = load_atlas(args.atlas, args.atlas_landmarks) if args.atlas else load_default_atlas()
    if atlas.landmarks is None:
        raise KneenavError("the atlas has no landmarks: pass --atlas-landmarks")
    return atlas


def _entries(args):
    from ..cohort import cohort_info, read_manifest, synthetic_manifest

    if args.manifest:
        return read_manifest(args.manifest)
    folder = args.out / "cohort"
    entries = read_manifest(synthetic_manifest(folder, args.synthetic, args.seed,
                                               directory=args.femurs))
    bases = (cohort_info(folder) or {}).get("bases") or []
    names = [b["name"] if isinstance(b, dict) else str(b) for b in bases]
    used = sorted({e.base for e in entries if e.base})
    print(f"synthetic cohort: {len(entries)} femurs in {folder}, deformed from "
          f"{', '.join(used) or 'unknown base femurs'}"
          + (f" (base folder: {', '.join(names)})" if names and names != used else ""))
    return entries


def _sensitivity_patients(entries, atlas):
    from ..atlas import Atlas
    from ..cohort import atlas_bone_patients, exclusion_note, load_entry

    loaded = {e.id: load_entry(e) for e in entries}
    own = atlas_bone_patients(entries, atlas, {k: v[0] for k, v in loaded.items()})
    print(exclusion_note(atlas.name, own))
    patients = {k: Atlas(s, lm, k) for k, (s, lm) in loaded.items() if k not in own}
    if not patients:
        from ..errors import KneenavError

        raise KneenavError(f"every patient is the atlas's own bone ({atlas.name}): nothing to "
                           "evaluate; use more patients or another atlas")
    return patients


def _check_options(args) -> None:
    """Every option checked before any work (a cohort takes tens of seconds to build)."""
    import math

    from ..errors import KneenavError

    def bad(flag, why):
        raise KneenavError(f"{flag} {why}")

    if args.out.exists() and not args.out.is_dir():
        bad("--out", f"{args.out} is a file; give a folder (it is created if missing)")
    for flag, value, least in (("--points", getattr(args, "points", None), 4),
                               ("--trials", getattr(args, "trials", None), 1),
                               ("--workers", args.workers, 1),
                               ("--synthetic", args.synthetic, 1)):
        if value is not None and value < least:
            bad(flag, f"must be at least {least}, got {value}")
    for flag, value in (("--rotation-deg", getattr(args, "rotation_deg", None)),
                        ("--translation-mm", getattr(args, "translation_mm", None))):
        if value is not None and not (math.isfinite(value) and value >= 0):
            bad(flag, f"must be a finite number >= 0, got {value}")
    tol = getattr(args, "tolerance", None)
    if tol is not None and not (math.isfinite(tol) and 0 < tol < 1):
        bad("--tolerance", f"is a relative RMS change, 0 < tolerance < 1, got {tol}")
    conf = getattr(args, "configurations", None)
    if conf is not None and not 1 <= conf <= 3:
        bad("--configurations", f"must be 1, 2 or 3, got {conf}")
    if args.study == "patient-atlas" and args.synthetic is not None and args.synthetic < 3:
        bad("--synthetic", f"{args.synthetic} is too few for patient-atlas: the t/F tests need "
            "at least two patients besides the one used as atlas")


def run(args) -> int:
    from ..evaluation import ResultStore
    from ..evaluation.runner import connect_scheduler

    _check_options(args)
    args.out.mkdir(parents=True, exist_ok=True)
    store = ResultStore(args.out / "results.jsonl")  # a damaged file is reported first
    scheduler = own = None
    if args.scheduler is not None:  # checked (and connected) before any work
        scheduler, own = connect_scheduler(args.scheduler)
    try:
        return _run(args, store, scheduler)
    finally:
        if own:
            scheduler.close()


def _run(args, store, scheduler) -> int:
    import pandas as pd

    from ..evaluation.plots import tre_figure

    tol = getattr(args, "tolerance", None)
    opts = {} if tol is None else {"tolerance": tol}
    kw = dict(seed=args.seed, workers=args.workers, scheduler=scheduler,
              progress=not args.no_progress, store=store, **opts)
    atlas = _atlas(args)
    entries = _entries(args)
    with pd.option_context("display.width", 200, "display.float_format", "{:.3f}".format):
        if args.study == "sensitivity":
            from ..evaluation import sensitivity_study

            r = sensitivity_study(_sensitivity_patients(entries, atlas), atlas,
                                  trials=args.trials, rotation_deg=args.rotation_deg,
                                  translation_mm=args.translation_mm, n_points=args.points,
                                  all_vertices=args.all_vertices, **kw)
            paths = r.save(args.out)
            print(r.format_table())
        elif args.study == "cohort":
            from ..cohort import cohort_study

            r = cohort_study(entries, atlas, n_points=args.points,
                             all_vertices=args.all_vertices, **kw)
            paths = r.save(args.out)
            tre_figure(r.results, args.out / "figure2.png")
            print("Cohort study: TRE per measurement (estimate - truth)")
            print(r.format_summary())
        elif args.study == "fracture":
            return _fracture(args, atlas, entries, kw)
        else:
            from ..cohort import patient_as_atlas_study

            r = patient_as_atlas_study(entries, args.patient, atlas, n_points=args.points,
                                       all_vertices=args.all_vertices, **kw)
            paths = r.save(args.out)
            tre_figure(r.results, args.out / "figure2.png")
            print(r.format_table())
    for k, v in paths.items():
        print(f"wrote {k}: {v}")
    return 0


def _fracture(args, atlas, entries, kw) -> int:
    from ..cohort import exclusion_note
    from ..fracture.study import fracture_study, summary
    from ..io import write_json_atomic

    kw = {k: v for k, v in kw.items() if k in ("seed", "workers", "scheduler", "progress",
                                               "store")}
    records, excluded = fracture_study(entries, atlas, configurations=args.configurations,
                                       **kw)
    print(exclusion_note(atlas.name, excluded))
    t = summary(records)
    failed = [r for r in records if not r.get("ok")]
    print(f"Fracture study, atlas {atlas.name}: {len(records) - len(failed)} of "
          f"{len(records)} cases measured; |error| per DOF (mm / deg)")
    for r in failed:
        print(f"  FAILED {r['reason']}")
    if not t.empty:
        print(t.to_string())
        print(f"rejected by the verdict: {t.attrs['rejected']} (their errors are in the "
              f"table); rotation_ambiguous: {t.attrs['ambiguous']}; fits not converged: "
              f"{t.attrs['not_converged']}; median time per case "
              f"{t.attrs['time_s_median']:.1f} s")
        t.to_csv(args.out / "fracture_summary.csv")
    write_json_atomic(args.out / "fracture_records.json", records)
    print(f"wrote {args.out / 'fracture_records.json'}")
    return 0
