"""How much of the fracture study's error is the frame's, not the fragment's pose.

The malalignment is expressed in the fracture frame: z the anatomic axis, x the posterior
condylar line, origin the proximal fragment's most distal full section. The truth uses the
*patient's* intact femur for these; a measurement has only the atlas's, carried by the
proximal fit. This re-expresses each accepted measured displacement (rep 0, every arm but
the oracle) in

* the patient's true frame (``true_frame``): what is left is the error of the distal
  fragment's reduced (neutral) pose alone;
* the frame with the patient's true z axis but the measured x turn and origin
  (``true_z``): what the atlas's anatomic-axis tilt adds;
* the measured frame itself, the truth's motion re-expressed in it (``atlas_frame``): the
  score in the paper's frame (Crookshank et al. define the fracture frame on the atlas),
  the same physical truth with the axes the measurement can know.

It needs no new measurement: the study's records hold the measured frame
(``input_to_frame``) and displacement, and (since 2026-12-24) the true frame
(``truth_frame_to_mesh``); for older records the true frame comes from re-simulating the
case (the same seeded draws). Run on a finished study directory::

    python studies/fracture_frame_attribution.py STUDY_DIR --seed S [--synthetic 7]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np

from kneenav.errors import KneenavError
from kneenav.evaluation.store import ResultStore
from kneenav.fracture.decompose import DOF, decompose
from kneenav.fracture.malalignment_result import score
from kneenav.transforms import invert

FRAMES = ("measured", "true_z", "true_frame", "atlas_frame")


def _study():
    path = Path(__file__).resolve().parent / "fracture_malalignment.py"
    spec = importlib.util.spec_from_file_location("fracture_malalignment_study", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _err(m, truth: dict, leg_error_mm: float) -> dict:
    """``score``'s per-DOF error of decomposition ``m``; the leg length's, no frame's, as
    given."""
    return score({**{k: getattr(m, k) for k in DOF}, "leg_length_mm": leg_error_mm},
                 {**{k: truth[k] for k in DOF}, "leg_length_mm": 0.0})["error"]


def attribute(record: dict, frame_to_mesh) -> dict:
    """The record's per-DOF error with its measured displacement expressed in each of
    :data:`FRAMES` (``frame_to_mesh``: the patient's true case frame -> the scan, 4 x 4)."""
    F = np.asarray(record["input_to_frame"], float)  # scan -> measured case frame
    D = np.asarray(record["displacement"], float)
    f2m = np.asarray(frame_to_mesh, float)
    D_scan = invert(F) @ D @ F
    side, leg = record["side"], record["error"]["leg_length_mm"]
    out = {"measured": _err(decompose(D, record["atlas_side"]), record["truth"], leg),
           "true_frame": _err(decompose(invert(f2m) @ D_scan @ f2m, side), record["truth"],
                              leg)}
    # the patient's z, the measured condylar line projected perpendicular to it, the
    # measured origin (a mirrored atlas's frame is a reflection of the scan: its x, lateral,
    # brought back to the scan points away from the patient's right, the truth's x)
    to_scan = invert(F)
    z = f2m[:3, 2]
    x = to_scan[:3, 0] - (to_scan[:3, 0] @ z) * z
    x /= np.linalg.norm(x)
    if np.linalg.det(to_scan[:3, :3]) < 0:
        x = -x
    G = np.eye(4)
    G[:3, 0], G[:3, 1], G[:3, 2] = x, np.cross(z, x), z
    G[:3, 3] = to_scan[:3, 3]
    out["true_z"] = _err(decompose(invert(G) @ D_scan @ G, side), record["truth"], leg)
    # the true motion in the measured frame: the paper's frame, the atlas's axes carried by
    # the proximal fit (both motions about the measured origin, in the atlas's side)
    if "true_motion" in record:
        T_true = np.asarray(record["true_motion"], float)
        truth = decompose(F @ T_true @ invert(F), record["atlas_side"])
        out["atlas_frame"] = _err(decompose(D, record["atlas_side"]),
                                  {k: getattr(truth, k) for k in DOF}, leg)
    return out


def summarise(rows: list[tuple[str, dict]], tolerances: dict) -> dict:
    """Per arm: mean |error| per DOF and the runs outside any of ``tolerances`` in each
    frame."""
    out: dict = {}
    for arm in sorted({a for a, _ in rows}):
        got = [r for a, r in rows if a == arm]
        out[arm] = {"n": len(got)}
        for f in FRAMES:
            have = [r[f] for r in got if f in r]  # atlas_frame: records with the true motion
            if not have:
                continue
            out[arm][f] = {k: float(np.mean([abs(r[k]) for r in have])) for k in DOF}
            out[arm][f]["outside"] = int(sum(any(abs(r[k]) > t for k, t in
                                                 tolerances.items()) for r in have))
            out[arm][f]["n"] = len(have)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study_dir", type=Path)
    ap.add_argument("--seed", type=int, required=True, help="the study's --seed")
    ap.add_argument("--synthetic", type=int, default=7, help="the study's --synthetic")
    args = ap.parse_args(argv)
    path = args.study_dir / "results.jsonl"
    if not path.is_file():
        print(f"error: no {path}: give the --out folder of a fracture study", file=sys.stderr)
        return 2
    study = _study()
    try:  # the study's own reader: a damaged line is an error naming it
        records = ResultStore(path).records()
    except KneenavError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    frames, rows, lacking = {}, [], 0
    for r in records:
        if not (r.get("ok") and r.get("accepted") and r["rep"] == 0 and r["arm"] != "own"):
            continue
        if not {"input_to_frame", "displacement"} <= r.keys():
            lacking += 1  # recorded before the study kept the measured frame
            continue
        key = (r["patient"], r["config"])
        if "truth_frame_to_mesh" in r:  # recorded since 2026-12-24
            frames[key] = r["truth_frame_to_mesh"]
        elif key not in frames:
            surface, lm, _ = study.patients(args.synthetic, args.seed)[r["patient"]]
            case = study.simulate_configuration(
                surface, lm, r["config"], study.case_rng(args.seed, r["config"], r["patient"]))
            frames[key] = case.truth["frame_to_mesh"]
        a = attribute(r, frames[key])
        rows.append((r["arm"], a))
        if study._independent(r):  # not the atlas's own bone nor a deformed copy of it
            rows.append((f"{r['arm']} (independent)", a))
    s = summarise(rows, study.FIVE_TOLERANCES)
    print(f"accepted runs (rep 0, not the oracle), mean |error|; outside: any of the five "
          f"tolerances ({', '.join(study.FIVE_TOLERANCES)})")
    if lacking:
        print(f"left out: {lacking} accepted runs recorded without their measured frame "
              "(rerun the study to include them)")
    for arm, a in s.items():
        for f in (f for f in FRAMES if f in a):
            print(f"{arm:>14} {a[f]['n']:3d} {f:>11}: " + "  ".join(
                f"{k.split('_')[0][:5]} {a[f][k]:5.2f}" for k in DOF) +
                f"  outside {a[f]['outside']}")
    (args.study_dir / "frame_attribution.json").write_text(json.dumps(s, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
