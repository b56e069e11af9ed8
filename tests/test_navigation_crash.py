"""A session survives SIGKILL at any point: a child process digitizes landmarks and points and
registers (one change per call, an ``ack`` line after each call returns) and is killed at
random moments; the reopened session always equals its last acknowledged state (or the one
change after it, durable but not yet acknowledged), and the child goes on from there."""

from __future__ import annotations

import hashlib
import json
import os
import select
import signal
import time

import numpy as np
import pytest

from kneenav.navigation import NavigationSession
from kneenav.navigation import demo as sim
from kneenav.navigation.session import DIGITIZED_LANDMARKS

KILLS = 24
CHUNK = 12  # points per add_points call

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork (POSIX)")


def _plan(seed: int) -> list:
    """ops[r] makes revision r (r = 1 creates the session)."""
    rng = np.random.default_rng(seed)
    patient = sim.simulated_patient(seed)
    lms = sim.digitize_landmarks(patient, 1.0, rng)
    hip = patient.to_reference(patient.landmarks.hip_center[None])[0]
    ops = [None, None]
    ops += [("landmark", n, lms[n]) for n in DIGITIZED_LANDMARKS]
    ops.append(("landmark", "hip_center", hip))
    pts = sim.digitize_regions(patient, sim.DEMO_REGIONS, 0.3, rng)
    chunks = {r: [P[i:i + CHUNK] for i in range(0, len(P), CHUNK)] for r, P in pts.items()}
    k = 0
    while any(chunks.values()):  # round robin: every region early
        for r in pts:
            if chunks[r]:
                ops.append(("points", r, chunks[r].pop(0)))
                k += 1
                if k % 16 == 0:
                    ops.append(("register",))
        if k == 7:
            ops.append(("clear", "anterior"))
            ops.append(("landmark", "knee_center", lms["knee_center"] + 0.5))
    ops.append(("register",))
    return ops


def _apply(s: NavigationSession, op) -> None:
    if op[0] == "landmark":
        s.add_landmark(op[1], op[2])
    elif op[0] == "points":
        s.add_points(op[1], op[2])
    elif op[0] == "clear":
        s.clear_region(op[1])
    else:
        s.register()


def _canon(x):
    """Comparable across processes: timings dropped, floats to 10 significant digits."""
    if isinstance(x, dict):
        return {k: _canon(v) for k, v in x.items()
                if k not in ("time_s", "total_time_s", "kneenav_version")}
    if isinstance(x, list):
        return [_canon(v) for v in x]
    if isinstance(x, float):
        return float(f"{x:.10g}")
    return x


def _digests(s: NavigationSession) -> tuple[str, str]:
    d = s.to_dict()
    exact = hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()
    return exact, hashlib.sha1(json.dumps(_canon(d), sort_keys=True).encode()).hexdigest()


def _child(path, ops, w: int) -> None:
    """Runs in the forked child: never returns."""
    code = 0
    try:
        atlas = sim.demo_atlas()
        if path.exists():
            s = NavigationSession.open(path, atlas)
        else:
            s = NavigationSession(atlas, "right", path)
        os.write(w, f"ack {s.revision} {' '.join(_digests(s))}\n".encode())
        while s.revision < len(ops) - 1:
            _apply(s, ops[s.revision + 1])
            os.write(w, f"ack {s.revision} {' '.join(_digests(s))}\n".encode())
    except BaseException as exc:  # reported to the parent, which fails the test
        os.write(w, f"error {type(exc).__name__}: {exc}\n".encode())
        code = 3
    os._exit(code)


def _read_acks(r: int, buf: bytearray, acks: list, timeout: float) -> bool:
    """Collect ack lines for up to ``timeout`` s; False once the pipe is closed."""
    ready, _, _ = select.select([r], [], [], timeout)
    if not ready:
        return True
    data = os.read(r, 65536)
    if not data:
        return False
    buf += data
    while b"\n" in buf:
        line, _, rest = bytes(buf).partition(b"\n")
        buf[:] = rest
        word, *fields = line.decode().split(" ", 1)
        assert word == "ack", line.decode()
        rev, exact, canon = fields[0].split()
        acks.append((int(rev), exact, canon))
    return True


def test_sigkill_at_random_points_loses_nothing_acknowledged(tmp_path):
    ops = _plan(3)
    atlas = sim.demo_atlas()
    # the uninterrupted run, for the change that was durable but not yet acknowledged
    (tmp_path / "reference").mkdir()  # a session file's folder must exist
    ref = NavigationSession(atlas, "right", tmp_path / "reference" / "session.json")
    expected = {1: _digests(ref)[1]}
    for rev in range(2, len(ops)):
        _apply(ref, ops[rev])
        assert ref.revision == rev
        expected[rev] = _digests(ref)[1]
    f = tmp_path / "session.json"
    rng = np.random.default_rng(int(os.environ.get("KNEENAV_CRASH_SEED", 0)))
    kills, unacked, tmp_left, last, completed = 0, 0, 0, None, 0
    for _ in range(4 * KILLS):
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:
            os.close(r)
            _child(f, ops, w)
        os.close(w)
        acks, buf = [], bytearray()
        target = int(rng.integers(0, 5))  # kill after this many acks, plus a jitter
        jitter = float(rng.choice([0.0, rng.uniform(0, 0.002), rng.uniform(0, 0.05)]))
        if target == 0:  # while it reopens the file (and compacts it)
            jitter = float(rng.uniform(0, 0.01))
        alive, t0 = True, time.monotonic()
        while alive and len(acks) < target and time.monotonic() - t0 < 60:
            alive = _read_acks(r, buf, acks, 0.05)
        if alive:
            time.sleep(jitter)
            os.kill(pid, signal.SIGKILL)
        _, status = os.waitpid(pid, 0)
        while _read_acks(r, buf, acks, 0.0) and len(acks) < 10_000:
            pass
        os.close(r)
        killed = os.WIFSIGNALED(status)
        assert killed or os.WEXITSTATUS(status) == 0, buf.decode()
        if acks:
            last = acks[-1]
        elif last is None:  # killed while creating the file: nothing acknowledged yet
            if not f.exists():
                continue
            last = (0, "", "")
        for rev, _, canon in acks:  # the child's states are the uninterrupted run's
            assert canon == expected[rev], rev
        tmp_left += len(list(tmp_path.glob("session.json.*.tmp")))
        with NavigationSession.open(f, atlas) as s:
            exact, canon = _digests(s)
            assert s.revision in (last[0], last[0] + 1), (s.revision, last[0])
            if s.revision == last[0]:
                assert exact == last[1]  # exactly the last acknowledged state
            else:
                unacked += 1
            assert canon == expected[s.revision]
        assert not list(tmp_path.glob("session.json.*.tmp"))  # removed on open
        kills += killed
        if not killed:  # the child finished the whole plan: start a new session
            assert last[0] == len(ops) - 1, (last[0], len(ops) - 1)
            completed += 1
            f.unlink()
            f.with_name(f.name + ".journal").unlink()
            last = None
        if kills == KILLS:
            break
    # on a fast machine the plan can end before the 24th kill (17 on 2026-12-24): the
    # kills go on in a new session rather than stopping short
    assert kills == KILLS, (kills, completed, len(ops) - 1)
    with NavigationSession.open(f, atlas) as s:
        assert _digests(s)[1] == expected[s.revision]
    print(f"{kills} kills, {unacked} durable-but-unacknowledged changes, final revision "
          f"{last[0]} of {len(ops) - 1}, {tmp_left} stale temporary files removed")
