"""The fracture study's cases measured with the wrong ``--side``: what the side check
(:mod:`kneenav.fracture.handedness`) catches, and what it costs the right side.

Each case of an arm (the study's LHDL or MC22_r atlas, rep 0: the same pieces, samples
and atlas as ``fracture_malalignment.py``) is measured twice, with the patient's side and
with the other. Printed per side: the runs accepted, the runs the side check flags, those
whose only reason is the side check, and the femoral head's and condyles' mirrored / given
RMS ratios (the check's evidence); with the wrong side also the accepted runs' largest
errors, the wrong answers that would look right.

    python studies/fracture_side_check.py --seed S [--arm LHDL|MC22_r] [--json FILE]
    python studies/fracture_side_check.py --report FILE [FILE ...] [--plot side.png]

``--report`` re-prints saved ``--json`` files (no fit) and ``--plot`` draws every run's
mirrored / given ratio, per end in view, the right side against the wrong one, with the
thresholds.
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

OTHER = {"left": "right", "right": "left"}


def measure(seed: int, arm: str, progress=None) -> list[dict]:
    """One record per case: the run with the patient's side (``given``) and the other
    (``other``): verdict, reasons, side check and error, or why it failed."""
    from kneenav.fracture.malalignment import malalignment, score

    pats = study.patients(7, seed)
    todo = [(pid, c) for pid in pats for c in range(len(study.CONFIGURATIONS))
            if not (arm == "MC22_r" and pid == "MC22_femur_r")]
    out = []
    for pid, c in (progress or (lambda x: x))(todo):
        surface, lm, _ = pats[pid]
        case = study.simulate_configuration(surface, lm, c, study.case_rng(seed, c, pid))
        atlas = study.atlas_for(arm, pats[pid])
        truth = {k: case.truth[k] for k in study.DOFS}
        rec = {"patient": pid, "config": c, "side": lm.side}
        for name, side in (("given", lm.side), ("other", OTHER[lm.side])):
            try:
                r = malalignment(case.proximal, case.distal, list(case.comminution), side,
                                 atlas, rng=np.random.default_rng(0))
            except KneenavError as exc:
                rec[name] = {"failed": str(exc)}
                continue
            rec[name] = {"accepted": r.accepted, "reasons": list(r.reasons),
                         "side_check": r.as_dict()["side_check"],
                         "error": score(r.as_dict(), truth)["error"], "time_s": r.time_s}
        out.append(rec)
    return out


def _flagged(run: dict) -> bool:
    return bool((run.get("side_check") or {}).get("other_side"))


def report(records: list[dict]) -> dict:
    """Per side: runs, failures, accepted, flagged by the side check, flagged by it alone,
    and each end's mirrored / given ratios (min, max); the wrong side's accepted errors."""
    out = {}
    for name in ("given", "other"):
        runs = [r[name] for r in records if "failed" not in r[name]]
        ratios = {}
        for run in runs:
            sc = run["side_check"]
            if sc:
                ratios.setdefault(sc["end"], []).append(sc["mirrored_rms_mm"]
                                                        / sc["given_rms_mm"])
        side_reason = [x for x in runs if _flagged(x)]
        out[name] = {
            "runs": len(records), "failed": len(records) - len(runs),
            "accepted": sum(x["accepted"] for x in runs),
            "flagged": len(side_reason),
            "flagged_alone": sum(len(x["reasons"]) == 1 for x in side_reason),
            "no_end_in_view": sum(x["side_check"] is None for x in runs),
            # a mirrored fit that failed (NaN) is no evidence: left out of the range
            "ratios": {e: (float(np.nanmin(v)), float(np.nanmax(v)),
                           int(np.isfinite(v).sum())) for e, v in ratios.items()},
            "accepted_errors": [
                {"patient": r["patient"], "config": r["config"],
                 **{k: round(v, 1) for k, v in r[name]["error"].items()}}
                for r in records if r[name].get("accepted")] if name == "other" else [],
        }
    return out


def print_report(s: dict, what: str) -> None:
    print(f"{what}: {s['given']['runs']} cases, each with its side and the other")
    for name, label in (("given", "the patient's side"), ("other", "the other side")):
        g = s[name]
        ratios = "; ".join(f"{e} {lo:.2f}-{hi:.2f} ({n})" for e, (lo, hi, n) in
                           sorted(g["ratios"].items()))
        print(f"  {label:18s}: accepted {g['accepted']}, side check flags {g['flagged']} "
              f"({g['flagged_alone']} by it alone), failed {g['failed']}, no femoral head or "
              f"condyles in view {g['no_end_in_view']}; mirrored / given RMS: {ratios}")
    for e in s["other"]["accepted_errors"]:
        print(f"  ACCEPTED with the wrong side: {e}")


def plot(records: list[dict], path: Path) -> None:
    """Every run's mirrored / given RMS ratio per end in view (log scale), the patient's
    side against the other, and the thresholds below which the check calls the side wrong."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kneenav.fracture.handedness import OTHER_SIDE_RATIO

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, end in zip(axes, ("femoral head", "condyles"), strict=True):
        for x, (name, label, colour) in enumerate((("given", "patient's side", "tab:blue"),
                                                   ("other", "other side", "tab:red"))):
            q = [r[name]["side_check"]["mirrored_rms_mm"] / r[name]["side_check"]["given_rms_mm"]
                 for r in records if (r[name].get("side_check") or {}).get("end") == end]
            jitter = np.random.default_rng(x).uniform(-0.15, 0.15, len(q))
            ax.scatter(x + jitter, q, s=12, color=colour, alpha=0.6, label=f"{label} ({len(q)})")
        ax.axhline(OTHER_SIDE_RATIO[end], color="k", lw=1, ls="--",
                   label=f"threshold {OTHER_SIDE_RATIO[end]:g}")
        ax.set_yscale("log")
        ax.set_xticks([0, 1], ["patient's side", "other side"])
        ax.set_title(f"{end} in view")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("mirrored / given RMS of the automatic multi-start")
    fig.suptitle("the side check: below the line the side given is called wrong")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    from tqdm import tqdm

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0, help="the fracture study's --seed")
    ap.add_argument("--arm", default="LHDL", choices=("LHDL", "MC22_r"))
    ap.add_argument("--json", default=None, help="also write the records here")
    ap.add_argument("--report", nargs="+", default=None, metavar="JSON",
                    help="re-print saved --json files together instead of measuring")
    ap.add_argument("--plot", default=None, metavar="PNG", help="also draw the ratios")
    a = ap.parse_args(argv)
    try:
        if a.report:
            recs = []
            for f in a.report:
                try:
                    got = json.loads(Path(f).read_text())
                    if not isinstance(got, list) or not all("given" in r and "other" in r
                                                            for r in got):
                        raise ValueError("not a list of case records")
                except (OSError, ValueError, TypeError) as exc:
                    raise KneenavError(f"{f} is not a saved --json file of this script "
                                       f"({exc}): give the files it wrote") from None
                recs += got
            print_report(report(recs), f"{len(a.report)} saved file(s)")
        else:
            recs = measure(a.seed, a.arm, lambda x: tqdm(x, desc=f"{a.arm} cases"))
            print_report(report(recs), f"arm {a.arm}, seed {a.seed}")
    except KneenavError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if a.json and not a.report:
        Path(a.json).write_text(json.dumps(recs, indent=1))
    if a.plot:
        plot(recs, Path(a.plot))
        print(f"{a.plot} written")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
