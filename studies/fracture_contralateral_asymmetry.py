"""Issue #10's contralateral target against a measurement of the person's own asymmetry.

The target: with the patient's mirrored contralateral femur as the atlas, every error within
the measured left-right asymmetry of that person plus 0.5 mm / 0.5 deg. The asymmetry is
measured here on the two **intact** femurs, without the fracture pipeline: for each case,
the patient's intact bone surface over the proximal fragment's extent is fitted to the
mirrored contralateral femur (started from the two femurs' landmark frames, 9-DOF scaled
ICP on the area-weighted face centres, scales as the pipeline allows them: three with the
femoral head in view, one without), then the intact bone over the distal fragment's extent
rigidly to it (both the distal fit and a proximal piece of shaft's started at turns about
the shaft and shifts along it, the lowest RMS kept: a piece of shaft leaves both to
basins); the distal part's pose against the contralateral's, decomposed about the case
origin in the case frame, is the person's asymmetry in the six DOF *at that case's fracture
level* (a transform, not six numbers). Each displaced case's error is then
predicted from it exactly (the true motion written in that frame, after the asymmetry: as
``fracture_malalignment.propagated_floor`` does with the pipeline's own undisplaced run),
and the target holds for a case when measured minus predicted is within 0.5 mm / 0.5 deg
in x, y, flexion/extension, varus/valgus and rotation. (The axial position and leg length
come from the comminution's volume, not from the atlas's shape: reported apart.)

Also printed: the asymmetry against the pipeline's own undisplaced run (rep 3: what the
fragments' crops, cut faces and automatic start add to the anatomy), and the person's
clinical asymmetry: femoral version (neck axis, :mod:`kneenav.anatomy.neck`), neck-shaft
angle, head radius and hip-knee length of each femur.

    python studies/fracture_contralateral_asymmetry.py --seed S [--arm contralateral|LHDL]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import fracture_malalignment as study  # noqa: E402

from kneenav.errors import KneenavError  # noqa: E402

#: a face of a piece lies on the intact bone surface within this (mm); cut caps lie inside
ON_SURFACE_MM = 0.05
#: the starts of the distal fit, turned about the shaft (deg) and moved along it (mm), and of
#: a proximal piece of shaft's (the turns, moved by -10 / 0 / 10 mm): the shaft leaves both
#: to basins (from the landmark pose alone a distal fit ended 0.09 mm RMS worse, 3.5 deg
#: away, than the one reached from 5 mm up, which the pipeline had found)
PERIAXIAL_STARTS_DEG = (-20.0, -10.0, 0.0, 10.0, 20.0)
AXIAL_STARTS_MM = (-10.0, -5.0, 0.0, 5.0, 10.0)
DOF5 = ("x_mm", "y_mm", "flexion_extension_deg", "varus_valgus_deg", "rotation_deg")


def bone_samples(piece, intact) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted face centres of ``piece`` lying on the ``intact`` femur's surface."""
    from kneenav.fracture.align import face_samples

    d = intact.signed_distance(np.asarray(piece.triangles_center, float))
    return face_samples(piece, np.abs(d) < ON_SURFACE_MM)


def intact_asymmetry(case, surface, lm, atlas, head: bool, turns=None, shifts=None) -> dict:
    """The record ``propagated_floor`` needs (``input_to_frame``, ``displacement``,
    ``estimate``) for the intact femurs' asymmetry at this case's level. ``turns`` (deg) and
    ``shifts`` (mm): the starts about and along the shaft (default the module's)."""
    turns = PERIAXIAL_STARTS_DEG if turns is None else tuple(turns)
    shifts = AXIAL_STARTS_MM if shifts is None else tuple(shifts)
    from kneenav.anatomy.mirror import reflection
    from kneenav.fracture.align import FIT_NORMALS, settled
    from kneenav.fracture.decompose import decompose, recentre
    from kneenav.fracture.frame import fracture_frame
    from kneenav.fracture.refine import into_frame, within_scale_range
    from kneenav.registration import icp
    from kneenav.registration.damped import DAMPED_RIGID
    from kneenav.registration.scaled import ScaledRigidModel, axis_scales
    from kneenav.transforms import apply, invert

    atlas_side = atlas.landmarks.side
    M = reflection((0, 0, 0), (1, 0, 0)) if atlas_side != lm.side else np.eye(4)
    A = atlas.surface.transformed(invert(fracture_frame(atlas.landmarks)))
    intact = surface.transformed(M)
    prox = study._moved(case.proximal, M)
    back = np.linalg.inv(np.asarray(case.truth["distal_displacement_mesh"]))
    dist = study._moved(case.distal, M @ back)
    Xp, wp = bone_samples(prox, intact)
    # the landmark frames put the knee centres and axes together; a piece of shaft (no
    # head) and the distal part are also started turned about the shaft, lowest RMS kept
    landmark_start = invert(fracture_frame(lm.transformed(M)))
    best9 = None
    grid = [(t, z) for t in turns for z in sorted({min(shifts), 0.0, max(shifts)})]
    for turn, shift in (grid if not head else [(0.0, 0.0)]):
        start = _turned(landmark_start, turn, apply(landmark_start, Xp), shift)
        # the pipeline's scale rule: three with the femoral head in view, else one; one
        # also where three leave the plausible range
        for free in ([(True, True, True)] if head else []) + [(True, False, False)]:
            model = ScaledRigidModel(free, about=start)
            try:
                res9 = settled(icp(Xp, A, init=start, model=model, weights=wp,
                                   normals=FIT_NORMALS, max_iterations=300, tolerance=1e-10),
                               Xp, A, model, weights=wp)
            except KneenavError as exc:  # degenerate scales (seed 3's S06 c0, 3 scales)
                failed = str(exc)
                continue
            s = axis_scales(res9.transform, start)
            if within_scale_range(s):
                break
            failed = f"scales {np.round(s, 3).tolist()}"
        else:  # no fit from this start stayed within the plausible scales: not a measure
            continue
        if best9 is None or res9.rms < best9[0].rms:
            best9 = (res9, s)
    if best9 is None:
        raise KneenavError("the intact femurs could not be fitted within the atlas's scale "
                           f"range from any start ({failed})")
    res9, s = best9
    f = into_frame(prox, dist, A, res9.transform, s, near_planar=False)
    Xd, wd = bone_samples(f["dist_w"], intact.transformed(f["to_w"]))
    res_d = min((settled(icp(Xd, f["A_w"], init=_turned(np.eye(4), turn, Xd, shift),
                             model=DAMPED_RIGID, weights=wd, normals=FIT_NORMALS,
                             max_iterations=300, tolerance=1e-10),
                         Xd, f["A_w"], DAMPED_RIGID, weights=wd)
                 for turn in turns for shift in shifts),
                key=lambda r: r.rms)
    D = recentre(invert(res_d.transform), f["origin"])
    Tc = np.eye(4)
    Tc[:3, 3] = -f["origin"]
    return {"input_to_frame": (Tc @ f["to_w"] @ M).tolist(), "displacement": D.tolist(),
            "estimate": decompose(D, atlas_side).as_dict(), "atlas_side": atlas_side,
            "proximal_rms_mm": float(res9.rms), "distal_rms_mm": float(res_d.rms),
            "scales": [float(v) for v in s],
            "converged": bool(res9.converged and res_d.converged)}


def _turned(T, turn_deg: float, X, shift_mm: float = 0.0) -> np.ndarray:
    """``T`` followed by a turn about the frame's z through the centroid of ``X`` (already in
    the frame, deg) and a shift along z (mm)."""
    from kneenav.transforms import from_rotation_translation, rotation_about_axis

    turn = rotation_about_axis((0.0, 0.0, 1.0), turn_deg, np.asarray(X, float).mean(axis=0))
    return from_rotation_translation(np.eye(3), (0.0, 0.0, shift_mm)) @ turn @ T


def _wrapped(d: dict) -> dict:
    """Per-DOF values with the angles as the shortest turn (within +-180 deg)."""
    from kneenav.fracture.decompose import shortest_turn_deg

    return {k: shortest_turn_deg(v) if k.endswith("_deg") else v for k, v in d.items()}


def as_floor(a: dict, run: dict) -> dict:
    """The asymmetry ``a`` as the undisplaced record of ``run`` (a study record, rep 0) for
    ``propagated_floor``, with the run's own axial position: the pipeline moves its
    registered distal fragment along z to where the comminution puts it
    (``Td = Tz(axial) Td``, so the displacement gains ``Tz(-axial)`` on the right)."""
    from kneenav.fracture.decompose import decompose

    Tz = np.eye(4)
    Tz[2, 3] = -run["axial_correction_mm"]
    D = np.asarray(a["displacement"]) @ Tz
    return {**a, "ok": True, "arm": run["arm"], "patient": run["patient"],
            "config": run["config"], "rep": study.UNDISPLACED, "displacement": D.tolist(),
            "estimate": {**decompose(D, a["atlas_side"]).as_dict(),
                         "leg_length_mm": run["estimate"]["leg_length_mm"]}}


def clinical(surface, lm) -> dict:
    from kneenav.anatomy.neck import femoral_neck, femoral_version_deg

    neck = femoral_neck(surface, lm)
    return {"version_deg": femoral_version_deg(surface, lm, neck),
            "neck_shaft_deg": neck.neck_shaft_angle_deg, "head_radius_mm": neck.head_radius_mm,
            "length_mm": float(np.linalg.norm(lm.hip_center - lm.knee_center))}


def cases(seed: int, arm: str) -> list[tuple[str, int, str]]:
    """(patient, configuration, atlas) of the study's cases in ``arm``."""
    return [(j.pid, j.config, j.atlas_name) for j in study.jobs(7, seed, quick=False)
            if j.arm == arm and j.rep == 0]


def assess(seed: int, arm: str, progress=None) -> dict:
    """Per case of ``arm``: the study's run (rep 0) and undisplaced run (rep 3, the
    pipeline's floor), the intact femurs' asymmetry, and the displaced error against the
    asymmetry carried through the displacement. The asymmetry's axial position is the
    run's own (from the comminution: ``axial_correction_mm``), so x and y compare the
    registrations, not a leg-length error turned by the displacement's tilt."""
    todo = cases(seed, arm)
    if not todo:
        raise KneenavError(f"the fracture study has no {arm!r} arm")
    pats = study.patients(7, seed)
    out = []
    for pid, config, atlas_name in (progress or (lambda x: x))(todo):
        r = study.CaseJob(pid, config, arm, atlas_name, 7, seed)()[0]
        if not r.get("ok"):
            out.append({"patient": pid, "config": config, "failed": r.get("reason")})
            continue
        fl = study.CaseJob(pid, config, arm, atlas_name, 7, seed, rep=study.UNDISPLACED)()[0]
        pat = pats[pid]
        case = study._CACHE[("case", pid, config, seed)]
        try:
            a = intact_asymmetry(case, pat[0], pat[1], study.atlas_for(atlas_name, pat),
                                 r["femoral_head_in_view"])
        except KneenavError as exc:
            out.append({"patient": pid, "config": config, "failed": f"asymmetry: {exc}"})
            continue
        fake = as_floor(a, r)
        prop = study.propagated_floor([r, fake])[arm]["cases"][0]
        floor = None
        if fl.get("ok"):  # the asymmetry with the undisplaced run's own axial position
            asym_f = as_floor(a, fl)["estimate"]
            floor = {k: fl["estimate"][k] - asym_f[k] for k in DOF5}
        out.append({"patient": pid, "config": config, "accepted": r["accepted"],
                    "head": r["femoral_head_in_view"],
                    # with the run's axial position, as the prediction uses it
                    "asymmetry": {k: fake["estimate"][k] for k in DOF5},
                    "scales_asymmetry_minus_run": float(np.max(np.abs(
                        np.subtract(a["scales"], r["scales"])))),
                    "asymmetry_fit_rms_mm": [a["proximal_rms_mm"], a["distal_rms_mm"]],
                    "asymmetry_converged": a["converged"],
                    "floor_minus_asymmetry": floor,
                    "error": r["error"], "residual": prop["residual"],
                    "within": bool(a["converged"] and all(abs(prop["residual"][k]) <= 0.5
                                                          for k in DOF5))})
    return {"arm": arm, "seed": seed, "cases": out}


#: the clinical tolerances the shapes alone decide (leg length is the comminution's)
SHAPE_TOLERANCES = {k: v for k, v in study.FIVE_TOLERANCES.items() if k != "leg_length_mm"}


def ceiling(cases: list[dict]) -> dict:
    """What any registration of this atlas could reach (issue #10's "every case within x,
    y, leg length, flexion/extension and varus/valgus"): a case's *floor*, the intact
    femurs' disagreement carried through its displacement (measured minus the residual),
    within ``SHAPE_TOLERANCES``, against the run's own error within them and leg length's.
    Counts over the measured cases (failed and unconverged left out); ``outside``: the cases
    whose floor alone is outside (patient, configuration, the DOFs)."""
    out = {"n": 0, "floor_within": 0, "run_within": 0, "both": 0, "accepted": 0,
           "accepted_floor_within": 0, "outside": []}
    for c in cases:
        if "failed" in c or not c["asymmetry_converged"]:
            continue
        floor = _wrapped({k: c["error"][k] - c["residual"][k] for k in SHAPE_TOLERANCES})
        fw = all(abs(floor[k]) <= t for k, t in SHAPE_TOLERANCES.items())
        err = _wrapped(c["error"])
        rw = all(abs(err[k]) <= t for k, t in study.FIVE_TOLERANCES.items())
        out["n"] += 1
        out["floor_within"] += fw
        out["run_within"] += rw
        out["both"] += fw and rw
        out["accepted"] += bool(c["accepted"])
        out["accepted_floor_within"] += bool(c["accepted"]) and fw
        if not fw:
            out["outside"].append((c["patient"], c["config"], [
                k for k, t in SHAPE_TOLERANCES.items() if abs(floor[k]) > t]))
    return out


def report(res: dict, people: dict) -> None:
    print(f"arm {res['arm']}, seed {res['seed']}: {len(res['cases'])} cases")
    for name, c in people.items():
        print(f"  {name}: version {c['version_deg']:.1f} deg, neck-shaft "
              f"{c['neck_shaft_deg']:.1f} deg, head radius {c['head_radius_mm']:.1f} mm, "
              f"hip-knee {c['length_mm']:.1f} mm")
    short = {"x_mm": "x", "y_mm": "y", "flexion_extension_deg": "FE",
             "varus_valgus_deg": "VV", "rotation_deg": "rot"}
    print("  case             head acc | asymmetry (intact)            | pipeline floor - "
          "asymmetry       | error - asymmetry carried     | within")
    failed = [c for c in res["cases"] if "failed" in c]
    for c in failed:
        print(f"  {c['patient']:>12} c{c['config']}: the run failed: {c['failed']}")
    res = {**res, "cases": [c for c in res["cases"] if "failed" not in c]}
    for c in res["cases"]:
        asym = " ".join(f"{c['asymmetry'][k]:6.1f}" for k in DOF5)
        f = c["floor_minus_asymmetry"]
        fl = "   n/a" * 5 if f is None else " ".join(f"{_wrapped(f)[k]:6.2f}" for k in DOF5)
        rs = " ".join(f"{c['residual'][k]:6.2f}" for k in DOF5)
        print(f"  {c['patient']:>12} c{c['config']} {c['head']!s:>5} {c['accepted']!s:>5} |"
              f"{asym} |{fl} |{rs} | {c['within']}")
    loose = [c for c in res["cases"] if not c["asymmetry_converged"]]
    for c in loose:
        print(f"  {c['patient']:>12} c{c['config']}: the intact femurs' fit did not converge;"
              " not counted")
    res = {**res, "cases": [c for c in res["cases"] if c["asymmetry_converged"]]}
    n = len(res["cases"])
    if not n:
        print("  no case measured: nothing to compare")
        return
    w = sum(c["within"] for c in res["cases"])
    acc = [c for c in res["cases"] if c["accepted"]]
    print(f"  within the asymmetry + 0.5 mm / 0.5 deg in {', '.join(short.values())}: {w} of "
          f"{n} ({sum(c['within'] for c in acc)} of {len(acc)} accepted)")
    for k in DOF5:
        r = np.abs([c["residual"][k] for c in res["cases"]])
        print(f"    {short[k]:>3}: |error - asymmetry carried| mean {r.mean():.2f}, max "
              f"{r.max():.2f}")
    print("    scales, asymmetry fit against the run's: max |difference| "
          f"{max(c['scales_asymmetry_minus_run'] for c in res['cases']):.3f}")
    for k in ("z_mm", "leg_length_mm"):
        e = np.abs([c["error"][k] for c in res["cases"]])
        print(f"    {k} error (from the comminution, not the asymmetry): mean {e.mean():.2f},"
              f" max {e.max():.2f}")
    c = ceiling(res["cases"])
    print(f"  the shapes' floor (the asymmetry carried) within the clinical tolerances in "
          f"x, y, FE, VV: {c['floor_within']} of {c['n']} (the best the pipeline's surface "
          f"objective can do with this atlas);"
          f" the run within the five: {c['run_within']} ({c['both']} of them where the "
          f"floor is); accepted {c['accepted']}, {c['accepted_floor_within']} where the "
          "floor is within")
    for pid, config, dofs in c["outside"]:
        print(f"    floor outside: {pid} c{config} in {', '.join(short[k] for k in dofs)}")


def main(argv=None) -> int:
    from tqdm import tqdm

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0, help="the fracture study's --seed")
    ap.add_argument("--arm", default="contralateral",
                    help="the study's arm (contralateral: 6 cases; LHDL: 27)")
    ap.add_argument("--json", default=None, help="also write the cases here")
    ap.add_argument("--report", default=None, metavar="JSON",
                    help="print the report of a saved --json file instead of measuring "
                         "(its own seed and arm)")
    a = ap.parse_args(argv)
    if a.report:
        try:
            saved = json.loads(Path(a.report).read_text())
            people = saved.pop("people")
            report(saved, people)
        except (OSError, ValueError, KeyError, TypeError, AttributeError, IndexError) as exc:
            print(f"error: {a.report} is not a saved --json file of this study ({exc!r}); "
                  "give the file this script wrote with --json", file=sys.stderr)
            return 2
        return 0
    try:
        res = assess(a.seed, a.arm, lambda x: tqdm(x, desc=f"{a.arm} cases"))
        people = {}
        pats = study.patients(7, a.seed)
        for pid, _, atlas_name in cases(a.seed, a.arm):
            atl = study.atlas_for(atlas_name, pats[pid])
            if pid not in people:
                people[pid] = clinical(*pats[pid][:2])
            if f"{atl.name} (atlas)" not in people:
                people[f"{atl.name} (atlas)"] = clinical(atl.surface, atl.landmarks)
    except KneenavError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    report(res, people)
    if a.json:
        Path(a.json).write_text(json.dumps({**res, "people": people}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
