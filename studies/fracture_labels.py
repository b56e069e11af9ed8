"""Label-volume input against mesh input for the fracture malalignment (issue #10, item 5).

Each case (a femur x one of the fracture study's 3 configurations,
``kneenav.fracture.study.CONFIGURATIONS``, drawn from ``--seed``) is measured twice per
atlas: from the
simulator's closed meshes, and from the same pieces voxelized into one label volume
(``kneenav.fracture.labels.voxelize``, 0.8 mm voxels) read back through marching cubes
(``label_malalignment``). Arms: ``own`` (the patient's own intact femur, the oracle) and
``LHDL`` (the default atlas). Records go to OUT/results.jsonl (resumable); a summary of
|error| per DOF, arm and input is printed.

    python studies/fracture_labels.py --out results/labels --patients MC22_femur_r,MC22_femur_l
"""

from __future__ import annotations

import argparse
import json
import time
from multiprocessing import Pool
from pathlib import Path

import numpy as np

DOFS = ("x_mm", "y_mm", "z_mm", "flexion_extension_deg", "varus_valgus_deg", "rotation_deg",
        "leg_length_mm")
_CACHE: dict = {}


def _case(pid: str, config: int, seed: int):
    from kneenav.anatomy.detection import detect_landmarks
    from kneenav.cohort.synthetic import FEMURS
    from kneenav.fracture.simulate import simulate_fracture
    from kneenav.fracture.study import CONFIGURATIONS
    from kneenav.surface import Surface

    key = (pid, config, seed)
    if key not in _CACHE:
        s = Surface.load(FEMURS / f"{pid}.ply")
        lm = detect_landmarks(s)
        (g0, g1), (o0, o1), pieces, fov = CONFIGURATIONS[config]
        rng = np.random.default_rng([seed, config, sum(map(ord, pid))])
        case = simulate_fracture(s, lm, rng, gap_mm=rng.uniform(g0, g1),
                                 oblique_deg=rng.uniform(o0, o1), comminution_pieces=pieces,
                                 fov_mm=fov)
        _CACHE.clear()
        _CACHE[key] = (s, lm, case)
    return _CACHE[key]


def run_one(job) -> dict:
    from kneenav.anatomy.mirror import mirror
    from kneenav.atlas import Atlas, load_default_atlas
    from kneenav.errors import KneenavError
    from kneenav.fracture.labels import label_malalignment, voxelize
    from kneenav.fracture.malalignment import malalignment, score

    pid, config, arm, inp, seed, voxel = job
    s, lm, case = _case(pid, config, seed)
    if arm == "own":
        atlas = Atlas(*mirror(s, lm)[:2], "own mirrored") if lm.side == "left" else \
            Atlas(s, lm, "own")
    else:
        atlas = load_default_atlas()
    rec = {"key": f"{pid}/c{config}/{arm}/{inp}", "patient": pid, "config": config,
           "arm": arm, "input": inp, "gap_mm": case.truth["gap_mm"],
           "oblique_deg": case.truth["oblique_deg"]}
    t = time.perf_counter()
    try:
        if inp == "mesh":
            d = malalignment(case.proximal, case.distal, list(case.comminution), lm.side,
                             atlas).as_dict()
        else:
            vol = voxelize([case.proximal, case.distal, *case.comminution],
                           [1, 2, *range(3, 3 + len(case.comminution))], voxel)
            t = time.perf_counter()  # the measurement, not the simulator's voxelization
            d = label_malalignment(vol, lm.side, atlas).as_dict()
    except KneenavError as exc:
        return {**rec, "ok": False, "reason": str(exc), "time_s": time.perf_counter() - t}
    except Exception as exc:  # a crash is a result too: recorded, the study goes on
        return {**rec, "ok": False, "reason": f"CRASH {type(exc).__name__}: {exc}",
                "time_s": time.perf_counter() - t}
    err = score(d, case.truth)["error"]
    rec.update(ok=True, error=err, time_s=time.perf_counter() - t,
               rotation_ambiguous=d["rotation_ambiguous"], fits_converged=d["fits_converged"],
               accepted=d["accepted"], unreliable=list(d["unreliable"]),
               leg_length_sections_mm=d["leg_length_sections_mm"] - case.truth["leg_length_mm"])
    if "leg_length_voxels_mm" in d:
        rec["leg_length_voxels_mm"] = d["leg_length_voxels_mm"] - case.truth["leg_length_mm"]
    return rec


def summary(records: list[dict]) -> None:
    keys = [*DOFS, "leg_length_sections_mm", "leg_length_voxels_mm"]
    for arm in ("own", "LHDL"):
        for inp in ("mesh", "labels"):
            rs = [r for r in records if r["arm"] == arm and r["input"] == inp]
            ok = [r for r in rs if r["ok"]]
            if not rs:
                continue
            cells = []
            for k in keys:
                v = [abs(r["error"][k] if k in DOFS else r[k]) for r in ok if
                     (k in DOFS or k in r)]
                cells.append(f"{k} {np.mean(v):.2f} ({np.max(v):.2f})" if v else f"{k} -")
            flag = sum(r["rotation_ambiguous"] or not r["fits_converged"] for r in ok)
            acc = sum(r.get("accepted", not (r["rotation_ambiguous"] or not r["fits_converged"]))
                      for r in ok)
            t = np.median([r["time_s"] for r in ok]) if ok else float("nan")
            print(f"{arm:5s} {inp:6s} {len(ok)}/{len(rs)} ok, {flag} flagged, {acc} accepted, "
                  f"median {t:.1f} s: " + "; ".join(cells))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--patients", default="MC22_femur_r,MC22_femur_l")
    ap.add_argument("--configs", default="0,1,2")
    ap.add_argument("--arms", default="own,LHDL")
    ap.add_argument("--voxel", type=float, default=0.8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.jsonl"
    done = [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []
    have = {r["key"] for r in done}
    jobs = [(p, int(c), arm, inp, a.seed, a.voxel) for p in a.patients.split(",")
            for c in a.configs.split(",") for arm in a.arms.split(",")
            for inp in ("mesh", "labels")]
    jobs = [j for j in jobs if f"{j[0]}/c{j[1]}/{j[2]}/{j[3]}" not in have]
    with Pool(a.workers) as pool, path.open("a") as f:
        for rec in pool.imap_unordered(run_one, jobs):
            f.write(json.dumps(rec) + "\n")
            f.flush()
            done.append(rec)
            print(rec["key"], "ok" if rec["ok"] else rec["reason"], flush=True)
    summary(done)


if __name__ == "__main__":
    main()
