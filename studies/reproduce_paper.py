"""Reproduce the published analyses end to end on a 15-patient synthetic cohort.

1. a 15-femur synthetic cohort (``kneenav.cohort.synthetic_cohort``, seed 2024) in OUT/cohort;
2. the 100-trial sensitivity study of every patient against the default atlas (Table 1);
3. the cohort study: every patient registered to the default atlas (summary, Figure 2);
4. patient 12 (P12) as the second atlas: the other 14 registered to both atlases,
   t-test on the means (alpha 0.01) and F-test on the variances (alpha 0.02), Figure 2
   with both atlases side by side.

Against each atlas the patients deformed from that atlas's own bone are left out (and
listed): a bone registered to a deformation of itself says nothing about other bones.
Everything is persisted as it completes in OUT/results.jsonl; re-running resumes.

    python studies/reproduce_paper.py --out results/paper            # full (minutes)
    python studies/reproduce_paper.py --out results/quick --quick    # 13 patients, 3 x 10
    python studies/reproduce_paper.py --out ... --scheduler tcp://host:8786
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import pandas as pd

from kneenav.atlas import Atlas, load_default_atlas
from kneenav.cohort import (
    atlas_bone_patients,
    cohort_study,
    exclusion_note,
    load_entry,
    patient_as_atlas_study,
    read_manifest,
    synthetic_manifest,
)
from kneenav.evaluation import sensitivity_study
from kneenav.evaluation.plots import tre_figure


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--quick", action="store_true",
                    help="13 patients (P12 exists); sensitivity 3 x 10 trials; 300 points")
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--scheduler", default=None)
    ap.add_argument("--femurs", type=Path, default=None,
                    help="folder of the real base femurs (default: $KNEENAV_FEMURS, else "
                    "shared/data/femurs beside the checkout)")
    ap.add_argument("--all-vertices", action="store_true",
                    help="cohort studies use every region vertex (as published)")
    args = ap.parse_args(argv)
    n, trials, points = (13, 10, 300) if args.quick else (15, 100, 1000)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    entries = read_manifest(synthetic_manifest(out / "cohort", n, args.seed,
                                               directory=args.femurs))
    atlas = load_default_atlas()
    kw = dict(seed=args.seed, workers=args.workers, scheduler=args.scheduler,
              store=out / "results.jsonl")
    pd.set_option("display.width", 200)
    pd.set_option("display.float_format", "{:.3f}".format)

    t0 = time.perf_counter()
    loaded = {e.id: load_entry(e) for e in entries}
    own = atlas_bone_patients(entries, atlas, {k: v[0] for k, v in loaded.items()})
    sens_ids = [e.id for e in entries if e.id not in own]
    sens_ids = sens_ids[:3] if args.quick else sens_ids
    patients = {k: Atlas(*loaded[k], k) for k in sens_ids}
    print(exclusion_note(atlas.name, own))
    sens = sensitivity_study(patients, atlas, trials=trials, n_points=points, **kw)
    sens.save(out / "sensitivity")
    print(f"\n== Sensitivity study ({points} points per patient)")
    print(sens.format_table())

    cohort = cohort_study(entries, atlas, n_points=points, all_vertices=args.all_vertices, **kw)
    cohort.save(out / "cohort_study")
    tre_figure(cohort.results, out / "cohort_study" / "figure2_default_atlas.png",
               title="TRE, default atlas")
    print("\n== Cohort study, default atlas: TRE per measurement (estimate - truth)")
    print(cohort.format_summary())

    pa = patient_as_atlas_study(entries, "P12", atlas, n_points=points,
                                all_vertices=args.all_vertices, **kw)
    pa.save(out / "patient_atlas")
    tre_figure(pa.results, out / "patient_atlas" / "figure2_both_atlases.png",
               title="TRE: default atlas vs patient P12 as atlas")
    print("\n== " + pa.format_table())
    print(f"\nall done in {time.perf_counter() - t0:.1f} s; outputs in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
