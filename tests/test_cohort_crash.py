"""SIGKILL a small sensitivity study at random points, resume each time: the final results
equal an uninterrupted run's (same records, same numbers). Needs only the shipped meshes."""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import time

import numpy as np
import pytest
from test_cohort_bases import quick_bases

from kneenav.cohort import cohort_info

#: kills in all (the issue asks for >= 20); a round ends when a resumed run completes
KILLS = 22
#: where a kill landed, judged from what it left on disk
STATES = ("before the cohort", "while writing the cohort", "cohort written, no records",
          "some records", "all records (writing tables)")


def _study(out, femurs):
    from kneenav.cli import main

    return ["study", "sensitivity", "--synthetic", "2", "--trials", "3", "--points", "60",
            "--workers", "1", "--no-progress", "--femurs", str(femurs), "--out", str(out)], main


def _child(out, femurs):
    fd = os.open(os.devnull, os.O_WRONLY)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    args, main = _study(out, femurs)
    os._exit(main(args))


def _run(out, femurs, kill_after=None) -> int | None:
    """Exit status of one run in a forked process; None when it was SIGKILLed first."""
    p = multiprocessing.get_context("fork").Process(target=_child, args=(out, femurs))
    p.start()
    p.join(kill_after)
    if p.exitcode is None:
        os.kill(p.pid, signal.SIGKILL)
        p.join(30)
        return None
    return p.exitcode


def _records(out):
    path = out / "results.jsonl"
    if not path.exists():
        return []
    recs = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    for r in recs:
        r.pop("time_s")  # the one field that varies run to run
    return sorted(recs, key=lambda r: r["key"])


@pytest.fixture(scope="module")
def femurs(tmp_path_factory):
    d = quick_bases(tmp_path_factory.mktemp("crash") / "femurs")
    for p in d.glob("atlasbone*"):
        p.unlink()  # both patients from MC22 right: none is the atlas's own bone
    return d


def test_killed_and_resumed_study_equals_an_uninterrupted_run(femurs, tmp_path):
    t0 = time.perf_counter()
    ref = tmp_path / "ref"
    assert _run(ref, femurs) == 0
    full = time.perf_counter() - t0
    want = _records(ref)
    assert len(want) == 6
    rng = np.random.default_rng(20261215)
    kills, rounds, landed = 0, 0, dict.fromkeys(STATES, 0)
    while kills < KILLS:
        rounds += 1
        out = tmp_path / f"round{rounds}"
        while True:
            delay = rng.uniform(0.0, full) if kills < KILLS else None  # then run to the end
            status = _run(out, femurs, kill_after=delay)
            if status is not None:
                assert status == 0
                break
            kills += 1
            n = len(_records(out))
            if cohort_info(out / "cohort") is None:
                where = STATES[1 if list(out.glob(".cohort.tmp-*")) else 0]
            else:
                where = STATES[2 if n == 0 else 3 if n < len(want) else 4]
            landed[where] += 1
        assert _records(out) == want, f"round {rounds}"
        assert (out / "sensitivity_table1.csv").read_text() == (
            ref / "sensitivity_table1.csv").read_text()
    print(f"{kills} SIGKILLs in {rounds} rounds, landed: {landed}; an uninterrupted run "
          f"{full:.1f} s")
    assert kills >= 20 and landed[STATES[1]] + landed[STATES[2]] + landed[STATES[3]] > 0
