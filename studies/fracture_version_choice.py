"""What choosing the atlas by femoral version could gain in rotation (issue #10's "option to
shrink" the periaxial error), from a finished fracture study's records.

With the femoral head in view, the rotation error follows the atlas's femoral version
against the patient's (about a third to a half of the difference reaches it). The several-
atlases arm keeps the atlas whose proximal 9-DOF fit has the lower RMS; this asks how much
better a choice that knew the version difference would do. Over the cases both the LHDL and
the MC22_r atlas measured with the head in view (rep 0, every completed run, and again the
cases both accepted), the mean and max |rotation error| of

* each atlas alone;
* the lower proximal RMS (``rms``; on the pairs both accepted this is what ``--atlas`` twice
  keeps, ``kneenav.fracture.atlas_choice.atlas_rank``, before its agreement rule);
* the smaller |version difference| (``version``: measured on the patient's *intact* femur,
  which a fracture case does not have: the most a version-aware choice could gain);
* the smaller rotation error (``best``: an oracle, the floor of any choice of one of them);

and the same over the cases whose patient derives from neither atlas's bone
(``independent``). No new measurement::

    python studies/fracture_version_choice.py STUDY_DIR [STUDY_DIR ...]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import fracture_malalignment as study  # noqa: E402

from kneenav.errors import KneenavError  # noqa: E402
from kneenav.evaluation.store import ResultStore  # noqa: E402

ATLASES = ("LHDL", "MC22_r")
CHOICES = ("LHDL", "MC22_r", "rms", "version", "best")


#: recorded since the study measured version on the neck axis (2026-12-24; the records
#: before hold a landmark proxy under the same version keys, which did not follow torsion)
NECK_VERSION_FIELD = "axial_correction_mm"


def pairs(records: list[dict]) -> list[dict]:
    """Per case both atlases completed with the femoral head in view (rep 0): each atlas's
    |rotation error|, proximal RMS, |version difference|, verdict, and whether the patient
    derives from neither atlas's bone. Records without the neck-axis version, or without a
    field this needs, raise."""
    from kneenav.fracture.decompose import shortest_turn_deg

    independent = study._independent
    by: dict = {}
    for r in records:
        if r.get("ok") and r.get("rep") == 0 and r.get("arm") in ATLASES:
            if NECK_VERSION_FIELD not in r:
                raise KneenavError(
                    f"{r.get('key', 'a record')} predates the neck-axis femoral version (its "
                    "version is the landmark proxy, which does not follow torsion): rerun "
                    "studies/fracture_malalignment.py into a new --out folder")
            by.setdefault((r.get("study"), r["patient"], r["config"]), {})[r["arm"]] = r
    out = []
    for key, d in sorted(by.items(), key=lambda kv: str(kv[0])):
        if set(d) != set(ATLASES) or not all(r["femoral_head_in_view"] for r in d.values()):
            continue
        out.append({"case": key, "independent": all(independent(r) for r in d.values()),
                    **{a: {"rotation": abs(shortest_turn_deg(float(r["error"]["rotation_deg"]))),
                           "rms": float(r["proximal_rms_mm"]),
                           "version": abs(float(r["patient_version_deg"])
                                          - float(r["atlas_version_deg"])),
                           "accepted": bool(r["accepted"])} for a, r in d.items()}})
    return out


def choose(p: dict, rule: str) -> float:
    """The |rotation error| the ``rule`` keeps for one pair (ties: the first atlas)."""
    if rule in ATLASES:
        return p[rule]["rotation"]
    key = {"rms": "rms", "version": "version", "best": "rotation"}[rule]
    a, b = (p[x] for x in ATLASES)
    return (a if a[key] <= b[key] else b)["rotation"]


def summarise(ps: list[dict]) -> dict:
    """Mean / max |rotation error| per choice over all pairs, the pairs both accepted, and
    the independent pairs (their counts as ``n``)."""
    groups = {"all": ps, "both accepted": [p for p in ps if all(p[a]["accepted"]
                                                                for a in ATLASES)],
              "independent": [p for p in ps if p["independent"]]}
    out = {}
    for name, g in groups.items():
        out[name] = {"n": len(g)}
        for rule in CHOICES:
            e = np.array([choose(p, rule) for p in g])
            out[name][rule] = (float(e.mean()), float(e.max())) if len(e) else None
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("studies", nargs="+", help="finished fracture study folders (--out)")
    a = ap.parse_args(argv)
    records = []
    try:
        for d in dict.fromkeys(Path(x).resolve() for x in a.studies):  # each folder once
            path = d / "results.jsonl"
            if not path.exists():
                raise KneenavError(f"{path} does not exist: give the --out folder of a "
                                   "finished studies/fracture_malalignment.py run")
            records += [{**r, "study": str(d)} for r in ResultStore(path).records()]
        try:
            ps = pairs(records)
        except KneenavError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise KneenavError(f"a record lacks what this needs ({exc!r}): give folders "
                               "written by studies/fracture_malalignment.py") from None
        if not ps:
            raise KneenavError("no case was measured by both the LHDL and the MC22_r atlas "
                               "with the femoral head in view: nothing to compare")
    except KneenavError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    s = summarise(ps)
    print("|rotation error| (deg), mean / max, head in view, LHDL and MC22_r both measured:")
    print(f"  {'cases':22s} " + " ".join(f"{c:>12s}" for c in CHOICES))
    for name, g in s.items():
        cells = ["         n/a" if g[c] is None else f"{g[c][0]:5.2f} /{g[c][1]:5.1f}"
                 for c in CHOICES]
        print(f"  {name + ' (' + str(g['n']) + ')':22s} " + " ".join(cells))
    print("  version: the smaller |version difference| on the intact femurs (not available "
          "from a fracture scan); best: the smaller error (an oracle)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
