"""Outcome bookkeeping for the fuzz suites: every case ends as a KneenavError or a valid result.

Set ``KNEENAV_FUZZ_LOG=path`` to append one ``test<TAB>category`` line per case (a
KneenavError's kind, or ``valid``); ``python tests/fuzz_outcomes.py path`` prints the counts.
"""

from __future__ import annotations

import collections
import os
import re
import sys

from kneenav.errors import KneenavError

#: message fragments that name the kind of a KneenavError, most specific first
KINDS = (
    "nested too deeply", "appears twice", "twice", "truncated", "cannot be opened",
    "longer than the OS", "not found", "is a folder", "implausible", "like metres",
    "not valid JSON", "not a number", "expected 3 values", "no x,y,z", "none named x, y, z",
    "contains no points", "no triangles", "could not read mesh", "degenerate", "NaN or inf",
    "NaN", "complex", "equal length", "real numbers", "integers", "do not exist", "missing",
    "lacks control points", "open", "pieces", "mm long", "elongated", "femoral head",
    "anterior from posterior", "notch", "trochlear groove", "shaft", "side", "markups",
    "unknown landmark", "coordinateSystem", "positive length", "bad value", "sphere",
    "mechanical axis", "shape", "must be",
)


def kind(exc: KneenavError) -> str:
    msg = str(exc)
    for k in KINDS:
        if k in msg:
            return k
    return "other: " + re.sub(r"[\d.]+", "#", msg)[:50]


def record(test: str, category: str) -> None:
    path = os.environ.get("KNEENAV_FUZZ_LOG")
    if path:
        with open(path, "a") as fh:
            fh.write(f"{test}\t{category}\n")


def outcome(test: str, fn, check):
    """Run ``fn()``; a KneenavError is recorded by kind, a result must pass ``check``.

    Any other exception propagates (the fuzz test fails on it).
    """
    try:
        result = fn()
    except KneenavError as exc:
        record(test, "KneenavError: " + kind(exc))
        return None
    check(result)
    record(test, "valid")
    return result


if __name__ == "__main__":
    counts = collections.Counter(tuple(line.rstrip("\n").split("\t", 1))
                                 for line in open(sys.argv[1]) if "\t" in line)
    tests = sorted({t for t, _ in counts})
    for t in tests:
        rows = sorted(((c, n) for (tt, c), n in counts.items() if tt == t), key=lambda r: -r[1])
        print(f"{t}: {sum(n for _, n in rows)} cases")
        for c, n in rows:
            print(f"  {n:6d}  {c}")
