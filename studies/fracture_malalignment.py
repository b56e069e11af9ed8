"""The femoral shaft fracture study (Crookshank et al. 2014, fully automatic).

9 femurs (MC22 right and left, and synthetic femurs derived from the shared ones) x 3
fracture configurations = 27 virtual cases with exact ground truth, each measured with:

* ``own``: the patient's own intact femur as the atlas (the oracle that tests the software);
* ``LHDL``: the smooth CT femur (the default atlas), like the paper's synthetic atlas;
* ``MC22_r``: an MRI femur, like the paper's cadaveric atlas (skipped for MC22_r itself);
* ``contralateral``: for MC22 right/left, the other side's femur, mirrored automatically;
* ``best``: of LHDL and MC22_r, the atlas with the lower proximal RMS (no truth used).

Per arm and DOF: mean +- SD of the absolute error, paired t-test LHDL vs MC22_r (alpha
0.05), Pearson correlation of each error with the gap and the shortest visible fragment,
the floor of every LHDL and contralateral case (``rep 3``: its distal fragment moved back
to where it broke off, so what is measured is the atlas's shape against the patient's),
repeatability (9 LHDL cases re-run: ``rep 1`` with other surface samples, ``rep 2`` with
the pipeline's own deterministic samples but every piece moved by a random rigid motion, a
different scan pose and so a different automatic start; mean and max absolute difference,
also split by rep 0's verdict: accepted or rejected), each displaced case's error predicted
from its floor carried through its displacement (``propagated_floor``), femoral
version of patient and atlas (the neck axis against the posterior condylar line,
:mod:`kneenav.anatomy.neck`) beside the rotation error, time per case, and a
figure (error vs gap per DOF, one colour per atlas). Resumable: records go to
OUT/results.jsonl as they finish (kneenav.evaluation.runner.run_jobs / ResultStore); a
folder written with another seed, another number of synthetic femurs, other code (this
script's or kneenav's) or other femur files is refused (one ``error:`` line), never mixed
in.

    python studies/fracture_malalignment.py --out results/fracture            # 27 cases
    python studies/fracture_malalignment.py --out results/fracture-q --quick  # 3 cases
    python studies/fracture_malalignment.py --out results/fracture --arms LHDL,own  # 54 runs
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from kneenav.errors import KneenavError
from kneenav.evaluation.runner import ResultStore, check_resumable, fingerprint, run_jobs
from kneenav.fracture.atlas_agreement import disagreement
from kneenav.fracture.atlas_choice import atlas_rank
from kneenav.fracture.decompose import shortest_turn_deg
from kneenav.fracture.study import CONFIGURATIONS, DOFS, simulate_configuration

#: ``rep`` of a run whose distal fragment is moved back to where it broke off: no
#: malalignment, so what it measures is the atlas's shape against the patient's (the
#: left-right asymmetry for the contralateral atlas), the floor of that case's error
UNDISPLACED = 3
#: the issue's clinical tolerances for the cases that must all pass (mm, deg)
FIVE_TOLERANCES = {"x_mm": 10.0, "y_mm": 10.0, "leg_length_mm": 10.0,
                   "flexion_extension_deg": 10.0, "varus_valgus_deg": 5.0}
PAPER = {"x_mm": 1.71, "y_mm": 2.24, "varus_valgus_deg": 3.45, "flexion_extension_deg": 1.86,
         "rotation_deg": 3.4, "leg_length_mm": 1.41}

_CACHE: dict = {}


def case_rng(seed: int, config: int, pid: str) -> np.random.Generator:
    """The random draws of one study case (patient ``pid``, configuration ``config``)."""
    return np.random.default_rng([seed, config, sum(map(ord, pid))])


def patients(n_synthetic: int, seed: int) -> dict:
    """id -> (Surface, landmarks, base bone name): MC22 right/left and synthetic femurs."""
    key = ("patients", n_synthetic, seed)
    if key not in _CACHE:
        from kneenav.cohort.synthetic import base_femurs, synthetic_cohort

        bases = base_femurs()
        out = {name: (s, lm, name) for name, s, lm in bases if name.startswith("MC22")}
        for f in synthetic_cohort(n_synthetic, seed, bases=bases, prefix="S"):
            out[f.id] = (f.surface, f.landmarks, f.base)
        _CACHE[key] = out
    return _CACHE[key]


def atlas_for(name: str, patient):
    from kneenav.anatomy.mirror import mirror  # noqa: F401  (mirroring happens in the pipeline)
    from kneenav.atlas import Atlas, load_atlas, load_default_atlas
    from kneenav.cohort.synthetic import FEMURS

    surface, lm, base = patient
    if name == "own":
        return Atlas(surface, lm, "own")
    key = ("atlas", name)
    if key not in _CACHE:
        if name == "LHDL":
            _CACHE[key] = load_default_atlas()
        elif name == "MC22_r":
            _CACHE[key] = load_atlas(FEMURS / "MC22_femur_r.ply", side="right")
        elif name == "MC22_l":
            _CACHE[key] = load_atlas(FEMURS / "MC22_femur_l.ply", side="left")
        else:
            raise ValueError(name)
    return _CACHE[key]


class CaseJob:
    """One fracture case measured with one atlas (picklable; one record)."""

    n_records = 1

    def __init__(self, pid, config, arm, atlas_name, n_synthetic, seed, rep=0):
        self.pid, self.config, self.arm, self.atlas_name = pid, config, arm, atlas_name
        self.n_synthetic, self.seed, self.rep = n_synthetic, seed, rep
        self.key = f"{pid}/c{config}/{arm}/r{rep}"
        self.fingerprint = study_fingerprint(n_synthetic, seed)

    def __call__(self) -> list[dict]:
        from kneenav.fracture.malalignment import malalignment, score

        pat = patients(self.n_synthetic, self.seed)[self.pid]
        surface, lm, base = pat
        ckey = ("case", self.pid, self.config, self.seed)
        if ckey not in _CACHE:
            _CACHE[ckey] = simulate_configuration(surface, lm, self.config,
                                                  case_rng(self.seed, self.config, self.pid))
        case = _CACHE[ckey]
        atlas = atlas_for(self.atlas_name, pat)
        rec = {"key": self.key, "fingerprint": self.fingerprint, "patient": self.pid,
               "base": base, "config": self.config, "arm": self.arm,
               "atlas": self.atlas_name, "rep": self.rep, "side": lm.side,
               "gap_mm": case.truth["gap_mm"], "oblique_deg": case.truth["oblique_deg"],
               "shortest_visible_mm": case.truth["shortest_visible_mm"],
               "truth": {k: case.truth[k] for k in DOFS},
               "patient_version_deg": _version(surface, lm),
               "atlas_version_deg": _version(atlas.surface, atlas.landmarks)}
        pieces = [case.proximal, case.distal, list(case.comminution)]
        if self.rep == UNDISPLACED:  # the same pieces, the distal one back in place
            back = np.linalg.inv(np.asarray(case.truth["distal_displacement_mesh"]))
            pieces[1] = _moved(case.distal, back)
            rec["truth"] = {k: 0.0 for k in DOFS} | {"leg_length_mm": case.truth["gap_mm"]}
        motion = np.asarray(case.truth["distal_displacement_mesh"])
        frame = np.asarray(case.truth["frame_to_mesh"])  # the patient's true case frame
        if self.rep == UNDISPLACED:
            motion = np.eye(4)
        if self.rep == 2:  # the same scan in another pose: every piece moved rigidly
            from scipy.spatial.transform import Rotation

            T = np.eye(4)
            T[:3, :3] = Rotation.random(random_state=self.rep).as_matrix()
            T[:3, 3] = [120.0, -80.0, 250.0]
            pieces = [_moved(pieces[0], T), _moved(pieces[1], T),
                      [_moved(c, T) for c in pieces[2]]]
            motion = T @ motion @ np.linalg.inv(T)
            frame = T @ frame
        t = time.perf_counter()
        try:
            r = malalignment(*pieces, lm.side, atlas,
                             rng=np.random.default_rng(1 if self.rep == 1 else 0))
        except KneenavError as exc:
            rec.update(ok=False, reason=str(exc), time_s=time.perf_counter() - t)
            return [rec]
        d = r.as_dict()
        rec.update(ok=True, estimate={k: d[k] for k in DOFS},
                   error=score(d, rec["truth"])["error"], proximal_rms_mm=r.proximal_rms_mm,
                   distal_rms_mm=r.distal_rms_mm, scales=list(r.scales), time_s=r.time_s,
                   overlap_after=r.after_reduction.overlap,
                   rotation_ambiguous=r.rotation_ambiguous,
                   fits_converged=r.fits_converged, accepted=r.accepted,
                   unreliable=list(r.unreliable), reasons=list(r.reasons),
                   femoral_head_in_view=r.femoral_head_in_view,
                   side_check=d["side_check"],
                   # what propagated_floor() needs: the measured frame and displacement,
                   # the true motion of the distal piece in this run's scan coordinates
                   input_to_frame=d["input_to_frame"], displacement=d["displacement"],
                   axial_correction_mm=r.axial_correction_mm,
                   atlas_side=atlas.landmarks.side, true_motion=motion.tolist(),
                   truth_frame_to_mesh=frame.tolist())
        return [rec]


def _version(surface, lm) -> float:
    """Femoral version of an intact femur (cached per femur within a worker)."""
    from kneenav.anatomy.neck import femoral_version_deg

    key = ("version", id(surface))
    if key not in _CACHE:
        _CACHE[key] = (surface, femoral_version_deg(surface, lm))  # holds the id's owner
    return _CACHE[key][1]


def _moved(mesh, T):
    m = mesh.copy()
    m.apply_transform(T)
    return m


def study_fingerprint(n_synthetic: int, seed: int) -> str:
    """What a record's numbers depend on besides its key: the seed, the number of
    synthetic femurs (their shapes follow it), this script's code, the femur files (the
    shared ones and the embedded atlas) and kneenav's code (``fingerprint``'s provenance):
    a folder of another seed, other code or other femurs is refused, not resumed into."""
    key = ("fingerprint", int(n_synthetic), int(seed))
    if key not in _CACHE:
        from kneenav.atlas import DEFAULT_ATLAS_MESH, data_path
        from kneenav.cohort.synthetic import FEMURS
        from kneenav.evaluation.provenance import code_text

        files = sorted(FEMURS.glob("*.ply")) + [data_path(DEFAULT_ATLAS_MESH)]
        femurs = hashlib.sha256()
        for f in files:
            femurs.update(f.name.encode() + b"\0" + f.read_bytes())
        script = hashlib.sha256(code_text(Path(__file__).read_text(encoding="utf-8"))
                                .encode()).hexdigest()[:16]
        _CACHE[key] = fingerprint(study="studies/fracture_malalignment", seed=int(seed),
                                  synthetic=int(n_synthetic), script=script,
                                  femurs=femurs.hexdigest()[:16])
    return _CACHE[key]


def jobs(n_synthetic: int, seed: int, quick: bool) -> list[CaseJob]:
    ids = ["MC22_femur_r", "MC22_femur_l"] + [f"S{i + 1:02d}" for i in range(n_synthetic)]
    configs = range(len(CONFIGURATIONS))
    if quick:
        ids, configs = ids[:3], [1]
    out = []
    for pid in ids:
        for c in configs:
            out.append(CaseJob(pid, c, "own", "own", n_synthetic, seed))
            out.append(CaseJob(pid, c, "LHDL", "LHDL", n_synthetic, seed))
            if pid != "MC22_femur_r":
                out.append(CaseJob(pid, c, "MC22_r", "MC22_r", n_synthetic, seed))
            if pid.startswith("MC22"):
                other = "MC22_l" if pid.endswith("_r") else "MC22_r"
                out.append(CaseJob(pid, c, "contralateral", other, n_synthetic, seed))
    # the anatomical floor: every LHDL and contralateral case with its distal fragment
    # back in place (rep 3)
    out += [CaseJob(j.pid, j.config, j.arm, j.atlas_name, n_synthetic, seed, rep=UNDISPLACED)
            for j in list(out) if j.arm in ("LHDL", "contralateral")]
    # repeatability: the first 9 LHDL cases again with other surface samples (rep 1) and
    # in another scan pose (rep 2)
    rep = [j for j in out if j.arm == "LHDL"][:9]
    out += [CaseJob(j.pid, j.config, "LHDL", "LHDL", n_synthetic, seed, rep=k)
            for k in (1, 2) for j in rep]
    return out


def analyse(records: list[dict], out: Path) -> dict:
    import pandas as pd
    from scipy import stats

    ok = [r for r in records if r["ok"]]
    rows = [{"patient": r["patient"], "config": r["config"], "arm": r["arm"], "rep": r["rep"],
             "independent": _independent(r),
             "gap_mm": r["gap_mm"], "shortest_visible_mm": r["shortest_visible_mm"],
             "proximal_rms_mm": r["proximal_rms_mm"], "time_s": r["time_s"],
             "rotation_ambiguous": r["rotation_ambiguous"],
             "flagged": r["rotation_ambiguous"] or not r.get("fits_converged", True),
             "accepted": not _unreliable(r),
             "version_diff_deg": r["atlas_version_deg"] - r["patient_version_deg"],
             "head": bool(r.get("femoral_head_in_view", False)),
             "other_side": bool((r.get("side_check") or {}).get("other_side", False)),
             "truth_x_mm": r["truth"]["x_mm"], "truth_y_mm": r["truth"]["y_mm"],
             # angle errors as the shortest turn also in records stored before score()
             # wrapped them (the results file is resumable)
             **{k: (shortest_turn_deg(r["error"][k]) if k.endswith("_deg")
                    else r["error"][k]) for k in DOFS},
             **{f"{k}_measured": k not in _unreliable(r) for k in DOFS},
             **{f"est_{k}": r["estimate"][k] for k in DOFS}} for r in ok]
    df = pd.DataFrame(rows)
    base = df[df.rep == 0]
    # best of LHDL / MC22_r: an accepted measurement first, then the proximal fit (no truth
    # used; kneenav.fracture.atlas_choice's rule)
    two = base[base.arm.isin(["LHDL", "MC22_r"])]
    best = two.loc[[min(g.index, key=lambda i: atlas_rank(two.accepted[i],
                                                          two.proximal_rms_mm[i]))
                    for _, g in two.groupby(["patient", "config"])]].copy()
    best["arm"] = "best"
    # as the CLI's --atlas A --atlas B: where both accepted and disagree beyond a tolerance,
    # nothing is measured (kneenav.fracture.atlas_agreement)
    # ... and where either atlas's side check found the other side (with_side_agreement)
    for i in best.index:
        pair = two[(two.patient == best.patient[i]) & (two.config == best.config[i])]
        g = pair[pair.accepted]
        if pair.other_side.any() or disagreement(
                [(arm, {k: g.loc[j, f"est_{k}"] for k in DOFS})
                 for j, arm in zip(g.index, g.arm, strict=True)]):
            best.loc[i, [f"{k}_measured" for k in DOFS]] = False
            best.loc[i, "accepted"] = False
    # best of two is independent only where neither atlas is the patient's base bone
    both = two.groupby(["patient", "config"]).independent.all()
    best["independent"] = [bool(both.get((p, c), False))
                           for p, c in zip(best.patient, best.config, strict=True)]
    arms = pd.concat([base, best])
    summary = {"cases": int(base[base.arm == "own"].shape[0]),
               "failed": [{"key": r["key"], "reason": r["reason"]} for r in records
                          if not r["ok"]], "arms": {}}
    for arm, g in arms.groupby("arm"):
        a = g[list(DOFS)].abs()
        summary["arms"][arm] = {"n": len(g), **{k: [float(a[k].mean()), float(a[k].std())]
                                                for k in DOFS},
                                "max": {k: float(a[k].max()) for k in DOFS},
                                "time_s_median": float(g.time_s.median()),
                                "rotation_ambiguous": int(g.rotation_ambiguous.sum()),
                                "flagged": int(g.flagged.sum()), **_verdicts(g)}
    # the cases whose patient is not derived from the atlas's own bone (a synthetic femur
    # is a deformed copy of a real one; with its base bone as the atlas it is near-oracle)
    summary["independent"] = {arm: {"n": len(g), **_verdicts(g)}
                              for arm, g in arms[arms.independent].groupby("arm")
                              if arm != "own"}
    # paired t-test LHDL vs MC22_r on |error|
    p = two.pivot_table(index=["patient", "config"], columns="arm", values=list(DOFS))
    summary["ttest_LHDL_vs_MC22_r"] = {}
    for k in DOFS:
        sub = p[k].dropna().abs() if k in p else None
        if sub is not None and {"LHDL", "MC22_r"} <= set(sub.columns) and len(sub) > 2:
            t, pv = stats.ttest_rel(sub["LHDL"], sub["MC22_r"])
            summary["ttest_LHDL_vs_MC22_r"][k] = {"t": float(t), "p": float(pv),
                                                  "significant": bool(pv < 0.05)}
    summary["pearson"] = {}
    for arm, g in base.groupby("arm"):
        if len(g) > 2:
            summary["pearson"][arm] = {
                k: {"gap": float(stats.pearsonr(g.gap_mm, g[k].abs())[0]),
                    "shortest_visible": float(stats.pearsonr(g.shortest_visible_mm,
                                                             g[k].abs())[0])}
                for k in DOFS if g[k].abs().std() > 0}
    summary["floor"] = floor(df)
    summary["propagated_floor"] = propagated_floor(records)
    summary["rotation_lever"] = rotation_lever(arms)
    summary["version_lever"] = version_lever(base)
    summary["repeatability"] = {name: repeatability(df, k)
                                for name, k in (("samples", 1), ("pose", 2))}
    summary["rotation_vs_version"] = base[base.arm != "own"][
        ["patient", "config", "arm", "version_diff_deg", "rotation_deg"]].round(2).to_dict(
        "records")
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    _figure(base, out / "error_vs_gap.png")
    _version_figure(base, out / "rotation_vs_version.png")
    return summary


def _unreliable(r: dict) -> list:
    """The DOFs the record's verdict did not vouch for (derived from its flags for records
    written before the verdict existed)."""
    if "unreliable" in r:
        return list(r["unreliable"])
    from kneenav.fracture.malalignment_result import KEYS, ROTATION_DEPENDENT

    if not r.get("fits_converged", True):
        return list(KEYS)
    return list(ROTATION_DEPENDENT) if r["rotation_ambiguous"] else []


#: the real bone behind each atlas arm (``own``: the patient's own, never independent)
ATLAS_BONE = {"LHDL": "LHDL_CT_femur_r", "MC22_r": "MC22_femur_r", "MC22_l": "MC22_femur_l"}


def _independent(r: dict) -> bool:
    """False where the atlas is the patient's own bone or the bone the synthetic patient was
    derived from (a deformed copy of it: near-oracle, 0.01-0.5 mm proximal RMS)."""
    if r["arm"] == "own":
        return False
    bone = ATLAS_BONE.get(r["atlas"], r["atlas"])
    return r.get("base", r["patient"]) != bone and r["patient"] != bone


def _verdicts(g) -> dict:
    """Cases within the five tolerances (x, y, leg length, flexion/extension, varus/valgus):
    all of them as estimated; accepted and within; rejected; and accepted but outside (a
    wrong answer the verdict let through), plus each DOF's |error| over its measured cases."""
    five = list(FIVE_TOLERANCES)
    inside = np.all([g[k].abs() <= v for k, v in FIVE_TOLERANCES.items()], axis=0)
    out = {"within_five": int(inside.sum()), "accepted": int(g.accepted.sum()),
           "accepted_within_five": int((inside & g.accepted).sum()),
           "accepted_outside_five": int((~inside & g.accepted).sum()),
           "measured": {}}
    # per DOF over the cases whose verdict measured it
    for k in DOFS:
        m = g[f"{k}_measured"].astype(bool)
        v = g.loc[m, k].abs()
        out["measured"][k] = {"n": int(m.sum()), "mean": float(v.mean()) if len(v) else None,
                              "max": float(v.max()) if len(v) else None,
                              **({"outside": int((v > FIVE_TOLERANCES[k]).sum())}
                                 if k in five else {})}
    return out


#: magnitudes compared with the floor: the distal fragment's tilt (deg) and shift (mm)
PAIRS = {"tilt_deg": ("flexion_extension_deg", "varus_valgus_deg"),
         "shift_mm": ("x_mm", "y_mm")}


def _turn(d):
    """Differences of angles (a Series named ``*_deg`` or a DataFrame's ``*_deg`` columns)
    as the shortest turn, within +-180 deg; millimetres unchanged."""
    if hasattr(d, "columns"):
        d = d.copy()
        for c in d.columns:
            if str(c).endswith("_deg"):
                d[c] = shortest_turn_deg(d[c])
        return d
    return shortest_turn_deg(d) if str(d.name).endswith("_deg") else d


def floor(df) -> dict:
    """Per arm with undisplaced runs: each case's error against its floor (the same pieces
    undisplaced: the atlas's shape against the patient's, for the contralateral atlas the
    person's left-right asymmetry as the pipeline sees it). ``within`` counts the cases whose
    |error| <= |floor| + 0.5 mm / 0.5 deg (the issue's contralateral target), per DOF and in
    all DOFs; ``excess``: mean / max of |error - floor|, what the displacement itself cost."""
    out = {}
    for arm in sorted(set(df[df.rep == UNDISPLACED].arm)):
        r0 = df[(df.arm == arm) & (df.rep == 0)].set_index(["patient", "config"])
        rf = df[(df.arm == arm) & (df.rep == UNDISPLACED)].set_index(["patient", "config"])
        common = r0.index.intersection(rf.index)
        if not len(common):
            continue
        e, f = r0.loc[common, list(DOFS)].copy(), rf.loc[common, list(DOFS)].copy()
        # the same shape mismatch is seen in other DOFs once the fragment is turned about
        # the shaft (a tilt fixed in the fragment: flexion/extension undisplaced, partly
        # varus/valgus turned 60 deg), so tilt and shift are also compared as magnitudes
        for name, (a, b) in PAIRS.items():
            e[name], f[name] = np.hypot(e[a], e[b]), np.hypot(f[a], f[b])
        keys = [*DOFS, *PAIRS]
        ok = e.abs() <= f.abs() + 0.5
        out[arm] = {"n": int(len(common)), "all_within": int(ok[list(DOFS)].all(axis=1).sum()),
                    "magnitudes_within": int(ok[["z_mm", "rotation_deg", "leg_length_mm",
                                                 *PAIRS]].all(axis=1).sum()),
                    **{k: {"within": int(ok[k].sum()),
                           "floor_mean": float(f[k].abs().mean()),
                           "excess_mean": float(_turn(e[k] - f[k]).abs().mean()),
                           "excess_max": float(_turn(e[k] - f[k]).abs().max())}
                       for k in keys}}
    return out


def propagated_floor(records: list[dict]) -> dict:
    """Each displaced case's error predicted from its undisplaced run (the floor), exactly:
    the same pieces give the same fits, so the measured displacement should be the true
    motion of the distal piece, written in the floor run's case frame, after the floor's own
    displacement ``E`` (``M_frame @ E``). ``residual``: measured minus predicted, what the
    displacement itself changed in the software's answer; ``within``: cases whose residual
    is <= 0.5 mm / 0.5 deg in every DOF and leg length, i.e. whose error lies within the
    anatomy's floor (for the contralateral atlas, the person's left-right asymmetry)
    carried through that case's displacement, plus 0.5 (the issue's contralateral target);
    ``predicted_error``: |predicted - truth|, the error the anatomy alone explains;
    ``frame_mm_deg``: how far the two runs' case frames differ (the same proximal fit)."""
    from scipy.spatial.transform import Rotation

    from kneenav.fracture.decompose import decompose

    keyed = {(r["arm"], r["patient"], r["config"], r["rep"]): r for r in records
             if r.get("ok") and "displacement" in r}
    out: dict = {}
    for (arm, pid, config, rep), r0 in sorted(keyed.items()):
        rf = keyed.get((arm, pid, config, UNDISPLACED))
        if rep != 0 or rf is None:
            continue
        F0, Ff = np.asarray(r0["input_to_frame"]), np.asarray(rf["input_to_frame"])
        M = Ff @ np.asarray(r0["true_motion"]) @ np.linalg.inv(Ff)
        pred = decompose(M @ np.asarray(rf["displacement"]), r0["atlas_side"]).as_dict()
        pred["leg_length_mm"] = rf["estimate"]["leg_length_mm"]
        keys = [*DOFS]
        res = {k: r0["estimate"][k] - pred[k] for k in keys}
        res = {k: shortest_turn_deg(v) if k.endswith("_deg") else v for k, v in res.items()}
        perr = {k: pred[k] - r0["truth"][k] for k in keys}
        perr = {k: shortest_turn_deg(v) if k.endswith("_deg") else v for k, v in perr.items()}
        dF = F0 @ np.linalg.inv(Ff)
        a = out.setdefault(arm, {"cases": []})
        a["cases"].append({"patient": pid, "config": config, "accepted": r0["accepted"],
                           "residual": res, "predicted_error": perr,
                           "frame_mm_deg": [float(np.linalg.norm(dF[:3, 3])), float(
                               np.degrees(Rotation.from_matrix(dF[:3, :3]).magnitude()))]})
    for a in out.values():
        c = a["cases"]
        res = {k: np.abs([x["residual"][k] for x in c]) for k in DOFS}
        a["n"] = len(c)
        # a NaN residual is no match (the comparison is False)
        a["within"] = int(sum(all(abs(v) <= 0.5 for v in x["residual"].values()) for x in c))
        a["not_finite"] = int(sum(not np.all(np.isfinite(list(x["residual"].values())))
                                  for x in c))
        a["residual_max"] = {k: float(np.nanmax(res[k])) for k in DOFS}
        a["residual_median"] = {k: float(np.nanmedian(res[k])) for k in DOFS}
        a["predicted_error_mean"] = {k: float(np.nanmean([abs(x["predicted_error"][k])
                                                          for x in c])) for k in DOFS}
        a["same_frame"] = int(sum(x["frame_mm_deg"][0] <= 0.01 and x["frame_mm_deg"][1] <= 0.01
                                  for x in c))
    return out


def rotation_lever(arms) -> dict:
    """How much of the accepted x/y error the rotation error explains: the estimated shift
    is, to first order, the true shift turned about the shaft by minus the periaxial error
    (the frame's x axis is the atlas's condylar line, turned from the patient's by about
    the same angle), so ``(Rz(-rotation error) - I) (true x, true y)`` is subtracted and the
    mean |x|, |y| before and after are reported, per arm (accepted runs, not ``own``)."""
    out = {}
    for arm, g in arms[(arms.rep == 0) & arms.accepted & (arms.arm != "own")].groupby("arm"):
        th = -np.radians(g.rotation_deg.to_numpy())
        tx, ty = g.truth_x_mm.to_numpy(), g.truth_y_mm.to_numpy()
        px = (np.cos(th) - 1) * tx - np.sin(th) * ty
        py = np.sin(th) * tx + (np.cos(th) - 1) * ty
        ex, ey = g.x_mm.to_numpy(), g.y_mm.to_numpy()
        out[arm] = {"n": int(len(g)),
                    "x_mm": [float(np.abs(ex).mean()), float(np.abs(ex - px).mean())],
                    "y_mm": [float(np.abs(ey).mean()), float(np.abs(ey - py).mean())],
                    "corr": [float(np.corrcoef(ex, px)[0, 1]), float(np.corrcoef(ey, py)[0, 1])]
                    if len(g) > 2 else None}
    return out


def version_lever(base) -> dict:
    """How much of the accepted rotation error the atlas's femoral version explains: per
    arm (not ``own``) and with / without the femoral head in view, the Pearson r and the
    least-squares slope of the rotation error on the version difference (atlas - patient),
    and the mean |version difference| and |rotation error| (deg)."""
    out = {}
    g0 = base[(base.rep == 0) & base.accepted & (base.arm != "own")]
    for (arm, head), g in g0.groupby(["arm", "head"]):
        dv, e = g.version_diff_deg.to_numpy(), g.rotation_deg.to_numpy()
        fit = len(g) > 2 and dv.std() > 0 and e.std() > 0
        out[f"{arm}, {'head' if head else 'no head'} in view"] = {
            "n": int(len(g)), "r": float(np.corrcoef(dv, e)[0, 1]) if fit else None,
            "slope": float(np.polyfit(dv, e, 1)[0]) if fit else None,
            "version_diff_mean": float(np.abs(dv).mean()),
            "rotation_error_mean": float(np.abs(e).mean())}
    return out


def repeatability(df, rep: int) -> dict:
    """Mean and max |difference| per DOF between the LHDL runs rep 0 and ``rep``: all
    cases, and split by rep 0's verdict (accepted: every DOF vouched for; rejected: some
    DOF not, for its periaxial angle, the shaft's fit, a creeping fit, ...)."""
    r0 = df[(df.arm == "LHDL") & (df.rep == 0)].set_index(["patient", "config"])
    r1 = df[(df.arm == "LHDL") & (df.rep == rep)].set_index(["patient", "config"])
    common = r0.index.intersection(r1.index)
    if not len(common):
        return {}
    diff = _turn(r0.loc[common, list(DOFS)] - r1.loc[common, list(DOFS)]).abs()
    accepted = r0.loc[common, "accepted"].astype(bool)
    out = {"n": int(len(common)), "n_rejected": int((~accepted).sum())}
    for name, sel in (("all", slice(None)), ("rejected", ~accepted), ("accepted", accepted)):
        d = diff[sel]
        out[name] = {k: {"mean": float(d[k].mean()), "max": float(d[k].max())}
                     for k in DOFS} if len(d) else {}
    return out


def _figure(df, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 4, figsize=(16, 7))
    for ax, k in zip(axes.ravel(), DOFS, strict=False):
        for arm, g in df.groupby("arm"):
            ax.scatter(g.gap_mm, g[k], s=14, label=arm)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_title(k)
        ax.set_xlabel("gap (mm)")
    axes.ravel()[-1].axis("off")
    axes.ravel()[0].legend(fontsize=8)
    fig.suptitle("malalignment error (estimate - truth) vs fracture gap")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _version_figure(base, path: Path) -> None:
    """Accepted rotation errors against the atlas-patient version difference, head in view
    or a proximal piece of shaft, one colour per arm, with the identity line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g0 = base[(base.rep == 0) & base.accepted & (base.arm != "own")]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8), sharex=True, sharey=True)
    for ax, head in zip(axes, (True, False), strict=True):
        for arm, g in g0[g0["head"] == head].groupby("arm"):
            ax.scatter(g.version_diff_deg, g.rotation_deg, s=16, label=arm)
        lim = max(25.0, float(np.abs(g0[["version_diff_deg", "rotation_deg"]]).max().max()))
        ax.plot([-lim, lim], [-lim, lim], "k--", lw=0.7, label="error = version difference")
        ax.axhline(0, color="k", lw=0.4)
        ax.axvline(0, color="k", lw=0.4)
        ax.set_title("femoral head in view" if head else "proximal piece of shaft")
        ax.set_xlabel("femoral version, atlas - patient (deg, neck axis)")
    axes[0].set_ylabel("periaxial rotation error (deg)")
    axes[0].legend(fontsize=8)
    fig.suptitle("accepted runs: rotation error against the atlas's femoral version")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def print_summary(s: dict) -> None:
    print(f"{s['cases']} cases per arm; failed runs: {len(s['failed'])}")
    for f in s["failed"]:
        print(f"  FAILED {f['key']}: {f['reason']}")
    head = f"{'arm':14s}" + "".join(f"{k:>24s}" for k in DOFS) + f"{'s/case':>8s}"
    print(head)
    print(f"{'paper':14s}" + "".join(
        f"{PAPER[k]:>24.2f}" if k in PAPER else f"{'-':>24s}" for k in DOFS))
    for arm, a in s["arms"].items():
        print(f"{arm:14s}" + "".join(f"{a[k][0]:>10.2f} +- {a[k][1]:5.2f} ({a['max'][k]:5.1f})"
                                     for k in DOFS) + f"{a['time_s_median']:8.2f}")
    print("(mean +- SD (max) of |error| per DOF)")
    print("measured only (the verdict's unreliable DOFs left out; n, mean (max)):")
    for arm, a in s["arms"].items():
        print(f"{arm:14s}" + "".join(
            f"{m['n']:>6d} {m['mean']:7.2f} ({m['max']:5.1f})   " if m["n"] else f"{'-':>24s}"
            for m in a["measured"].values()))
    print("within x, y, leg length, flexion/extension, varus/valgus tolerances: "
          + "; ".join(f"{arm} {a['within_five']} of {a['n']} (accepted {a['accepted']}: "
                      f"{a['accepted_within_five']} within, {a['accepted_outside_five']} "
                      "outside)" for arm, a in s["arms"].items()))
    print("independent cases only (the patient not derived from the atlas's bone), within "
          "the five: " + "; ".join(
              f"{arm} {a['within_five']} of {a['n']} (accepted {a['accepted']}: "
              f"{a['accepted_within_five']} within, {a['accepted_outside_five']} outside)"
              for arm, a in s.get("independent", {}).items()))
    print("flagged (rotation ambiguous / any flag incl. a fit at its iteration cap): "
          + ", ".join(f"{arm} {a['rotation_ambiguous']}/{a['flagged']} of {a['n']}"
                      for arm, a in s["arms"].items()))
    for arm, f in s.get("floor", {}).items():
        print(f"floor, {arm} ({f['n']} cases; undisplaced pieces; |error| <= |floor| + 0.5 in "
              f"every DOF: {f['all_within']}; in z, rotation, leg length, tilt and shift: "
              f"{f['magnitudes_within']}): " + ", ".join(
                  f"{k} {f[k]['floor_mean']:.2f} (within {f[k]['within']}, excess "
                  f"{f[k]['excess_mean']:.2f}/{f[k]['excess_max']:.2f})"
                  for k in (*DOFS, *PAIRS)))
    for arm, f in s.get("propagated_floor", {}).items():
        print(f"floor carried through each case's displacement, {arm} ({f['n']} cases, "
              f"{f['same_frame']} in the floor run's frame; measured - predicted <= 0.5 in "
              f"every DOF: {f['within']}): " + ", ".join(
                  f"{k} {f['residual_median'][k]:.2f}/{f['residual_max'][k]:.2f} (anatomy "
                  f"{f['predicted_error_mean'][k]:.2f})" for k in DOFS))
    lever = s.get("rotation_lever", {})
    if lever:
        print("x/y error explained by the rotation error turning the true shift (accepted; "
              "mean |error| before -> after subtracting it, correlation): " + "; ".join(
                  f"{arm} ({v['n']}) x {v['x_mm'][0]:.2f} -> {v['x_mm'][1]:.2f}, y "
                  f"{v['y_mm'][0]:.2f} -> {v['y_mm'][1]:.2f}"
                  + (f" (r = {v['corr'][0]:.2f} / {v['corr'][1]:.2f})" if v["corr"] else "")
                  for arm, v in lever.items()))
    vl = s.get("version_lever", {})
    if vl:
        print("rotation error against the femoral version difference (atlas - patient, neck "
              "axis; accepted): " + "; ".join(
                  f"{k} ({v['n']}): mean |version diff| {v['version_diff_mean']:.1f}, |rotation"
                  f" error| {v['rotation_error_mean']:.1f}"
                  + (f", r = {v['r']:.2f}, slope {v['slope']:.2f}" if v["r"] is not None
                     else "") for k, v in vl.items()))
    for name, rep in s["repeatability"].items():
        if not rep:
            continue
        print(f"repeatability, {name} (LHDL, {rep['n']} cases, {rep['n_rejected']} rejected; "
              "mean / max |difference|):")
        for part in ("all", "rejected", "accepted"):
            if rep[part]:
                print(f"  {part:9s} " + ", ".join(f"{k} {v['mean']:.3f}/{v['max']:.3f}"
                                                for k, v in rep[part].items()))
    for k, v in s["ttest_LHDL_vs_MC22_r"].items():
        print(f"paired t-test LHDL vs MC22_r {k}: t={v['t']:.2f} p={v['p']:.3f}"
              f"{' (significant)' if v['significant'] else ''}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--synthetic", type=int, default=7, help="synthetic femurs (default 7)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--scheduler", default=None, help="dask.distributed scheduler address")
    ap.add_argument("--quick", action="store_true", help="3 cases, for a smoke test")
    ap.add_argument("--repeatability", action="store_true",
                    help="only the 27 LHDL runs of the repeatability arms")
    ap.add_argument("--arms", default=None,
                    help="comma-separated arms to run (own,LHDL,MC22_r,contralateral); "
                         "default all, with the repeatability re-runs")
    args = ap.parse_args(argv)
    unknown = set(args.arms.split(",")) - {"own", "LHDL", "MC22_r", "contralateral"} \
        if args.arms else set()
    if unknown:
        ap.error(f"--arms: unknown {', '.join(sorted(unknown))}; choose from own, LHDL, "
                 "MC22_r, contralateral")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    store = ResultStore(out / "results.jsonl")
    try:
        todo = [j for j in jobs(args.synthetic, args.seed, args.quick)
                if not check_resumable(store, j.key, j.fingerprint)]
    except KneenavError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.repeatability:
        reps = {(j.pid, j.config) for j in todo if j.rep}
        todo = [j for j in todo if j.arm == "LHDL" and (j.pid, j.config) in reps]
    if args.arms:
        keep = set(args.arms.split(","))
        todo = [j for j in todo if j.arm in keep and not j.rep]
    run_jobs(todo, store, workers=args.workers, scheduler=args.scheduler, desc="fracture cases")
    summary = analyse(store.records(), out)
    print_summary(summary)
    print(f"summary.json, error_vs_gap.png and rotation_vs_version.png written to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
