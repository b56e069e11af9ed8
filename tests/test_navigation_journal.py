"""Session persistence: the append-only journal, its lock, crash leftovers and damaged files."""

from __future__ import annotations

import fcntl
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from kneenav import KneenavError
from kneenav.navigation import NavigationSession
from kneenav.navigation import demo as sim
from kneenav.navigation import journal as jn
from kneenav.navigation.journal import load_state


@pytest.fixture(scope="module")
def atlas():
    return sim.demo_atlas()


def _journal(f):
    return f.with_name(f.name + ".journal")


def _lines(f) -> list[dict]:
    return [json.loads(x) for x in _journal(f).read_text().splitlines()]


def _fill(s, rng, n=3):
    s.add_landmark("knee_center", [1.0, 2.0, 3.0])
    for region in ("anterior", "medial"):
        for _ in range(n):
            s.add_points(region, rng.normal(size=(4, 3)) * 30)


def test_changes_are_appended_lines_and_reopen_exactly(tmp_path, atlas):
    rng = np.random.default_rng(0)
    f = tmp_path / "s.json"
    s = NavigationSession(atlas, "right", f)
    snapshot = f.read_bytes()
    _fill(s, rng)
    s.clear_region("medial")
    s.add_points("medial", rng.normal(size=(2, 3)))
    s.registration_info = {"start": "landmarks", "n_points": 14, "accepted": False}
    s.add_landmark("knee_center", [4.0, 5.0, 6.0])  # re-digitized: replaces
    assert f.read_bytes() == snapshot  # no rewrite of the whole file per change
    lines = _lines(f)
    assert [r["revision"] for r in lines] == list(range(2, s.revision + 1))
    # a streamed batch is one line holding only the new points
    pts = [r for r in lines if r["event"].startswith("points anterior")]
    assert pts[1]["append"]["anterior"]["n"] == 4 and "set" not in pts[1]
    assert load_state(f) == s.to_dict()
    s.close()
    r = NavigationSession.open(f, atlas)
    assert r.to_dict() == s.to_dict()
    assert np.array_equal(r.points(), s.points())
    assert r.registration_info == s.registration_info
    assert _journal(f).read_bytes() == b""  # compacted on open
    assert json.loads(f.read_text()) == s.to_dict()
    r.add_points("lateral", np.ones((3, 3)))  # and it keeps journaling after a reopen
    r.close()
    assert NavigationSession.open(f, atlas).regions["lateral"].shape == (3, 3)


def _as_format_1(rec: dict) -> dict:
    """A region record as kneenav wrote it before format 2: exact reprs in one string."""
    P = jn.record_points(rec, "test")
    return {"n": rec["n"], "xyz": " ".join(map(repr, P.ravel().tolist()))}


def test_points_are_stored_exactly_and_a_format_1_file_still_opens(tmp_path, atlas):
    rng = np.random.default_rng(3)
    P = rng.normal(size=(5, 3)) * [1e-300, 1e300, 1.0]  # any float64, bit for bit
    rec = jn.points_record(P)
    assert rec["n"] == 5 and np.array_equal(jn.record_points(rec, "r"), P)
    assert np.array_equal(jn.record_points(_as_format_1(rec), "r"), P)
    # two records join as they are (24-byte points never pad base64)
    both = jn._joined(rec, jn.points_record(P[:2]), "r")
    assert set(both) == {"n", "f64le"} and np.array_equal(jn.record_points(both, "r"),
                                                          np.vstack([P, P[:2]]))
    mixed = jn._joined(_as_format_1(rec), jn.points_record(P[:2]), "r")
    assert np.array_equal(jn.record_points(mixed, "r"), np.vstack([P, P[:2]]))
    # a count that does not match its points is refused, not hidden by the join
    one = jn.points_record(P[:1])
    for bad in ({"n": 2, "f64le": one["f64le"]}, {"n": True, "f64le": one["f64le"]},
                {"n": 2, "xyz": "1 2 3"}):
        with pytest.raises(KneenavError, match="points, not|point count"):
            jn._joined(bad, {"n": 0, "f64le": one["f64le"]}, "r")
    # a record holding both forms is read by its f64le, joined or not
    both_forms = dict(one, xyz="9 9 9")
    joined = jn._joined(both_forms, _as_format_1(jn.points_record(P[1:2])), "r")
    assert np.array_equal(jn.record_points(joined, "r"), P[:2])
    # a session written by format 1: its snapshot and journal lines hold "xyz" text
    f = tmp_path / "s.json"
    s = NavigationSession(atlas, "right", f)
    _fill(s, rng)
    s.close()
    lines = _lines(f)
    for r in lines:
        for key in ("regions", "append"):
            for name, v in (r.get(key) or {}).items():
                r[key][name] = v if v is None else _as_format_1(v)
    _journal(f).write_text("".join(json.dumps(r) + "\n" for r in lines))
    snap = json.loads(f.read_text())
    assert snap["format_version"] == 2
    snap.update(format_version=1, regions={k: _as_format_1(v) for k, v in snap["regions"].items()})
    f.write_text(json.dumps(snap))
    r = NavigationSession.open(f, atlas)
    assert {k: v.tobytes() for k, v in r.regions.items()} == \
        {k: v.tobytes() for k, v in s.regions.items()}
    r.add_points("anterior", P)  # and goes on in format 2
    r.close()
    snap = json.loads(f.read_text())
    assert snap["format_version"] == 2 and "f64le" in snap["regions"]["medial"]
    assert np.array_equal(NavigationSession.open(f, atlas).regions["anterior"][-5:], P)


def test_a_batch_is_one_fsync_and_every_change_outside_one(tmp_path, atlas, monkeypatch):
    s = NavigationSession(atlas, "right", tmp_path / "s.json")
    calls = []
    real = os.fdatasync
    monkeypatch.setattr(jn.os, "fdatasync", lambda fd: (calls.append(fd), real(fd)))
    for _ in range(5):
        s.add_points("anterior", np.ones((1, 3)))
    assert len(calls) == 5
    with s.batch():
        for _ in range(50):
            s.add_points("anterior", np.ones((1, 3)))
        assert len(calls) == 5
    assert len(calls) == 6
    s.close()
    assert NavigationSession.open(tmp_path / "s.json", atlas).n_points == 55


def test_torn_last_line_is_ignored_a_damaged_middle_line_is_refused(tmp_path, atlas):
    f = tmp_path / "s.json"
    s = NavigationSession(atlas, "right", f)
    _fill(s, np.random.default_rng(1))
    good = s.to_dict()
    s.close()
    snapshot, data = f.read_bytes(), _journal(f).read_bytes()

    def crashed(journal: bytes):
        f.write_bytes(snapshot)
        _journal(f).write_bytes(journal)

    for torn in (b'{"revision": 99, "ev', b'{"revision": 99}', b"\x00\x00\x00\n"):
        crashed(data + torn)
        with NavigationSession.open(f, atlas) as r:
            assert r.to_dict() == good
    lines = data.split(b"\n")
    crashed(b"\n".join(lines[:2] + [b"{oops"] + lines[2:]))
    with pytest.raises(KneenavError, match="line 3 is damaged"):
        NavigationSession.open(f, atlas)
    crashed(b"\n".join(lines[:2] + lines[3:]))
    with pytest.raises(KneenavError, match="jumps from revision"):
        NavigationSession.open(f, atlas)


def test_lines_already_in_the_snapshot_are_skipped(tmp_path, atlas):
    """A crash between writing the new snapshot and emptying the journal."""
    f = tmp_path / "s.json"
    s = NavigationSession(atlas, "right", f)
    _fill(s, np.random.default_rng(2))
    journal = _journal(f).read_bytes()
    s.save()
    s.close()
    _journal(f).write_bytes(journal)
    with NavigationSession.open(f, atlas) as r:
        assert r.to_dict() == s.to_dict()


def test_a_failed_write_is_not_acknowledged_and_the_next_change_heals(tmp_path, atlas,
                                                                       monkeypatch):
    f = tmp_path / "s.json"
    s = NavigationSession(atlas, "right", f)
    s.add_points("anterior", np.ones((2, 3)))
    real = os.write

    def half_then_full(fd, data):
        monkeypatch.setattr(jn.os, "write", real)
        real(fd, bytes(data[:10]))  # a partial line, then the disk is full
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(jn.os, "write", half_then_full)
    with pytest.raises(OSError, match="No space"):
        s.add_points("anterior", np.zeros((3, 3)))
    with NavigationSession.open(f, atlas) as r:  # the crash case: torn line ignored
        assert r.n_points == 2
    s = NavigationSession.open(f, atlas)
    s.add_points("anterior", np.zeros((3, 3)))
    monkeypatch.setattr(jn.os, "write", half_then_full)
    with pytest.raises(OSError):
        s.add_points("medial", np.zeros((1, 3)))
    s.add_points("lateral", np.zeros((1, 3)))  # rewrites the whole file: consistent again
    want = s.to_dict()
    s.close()
    with NavigationSession.open(f, atlas) as r:
        assert r.to_dict() == want and r.n_points == 7


def test_a_second_process_is_refused_with_the_holders_pid(tmp_path, atlas):
    f = tmp_path / "s.json"
    s = NavigationSession(atlas, "right", f)
    code = ("import sys\nfrom kneenav.navigation import NavigationSession, demo\n"
            "for _ in range(2):\n"
            "    try:\n        NavigationSession.open(sys.argv[1], demo.demo_atlas()).close()\n"
            "        print('opened', flush=True)\n"
            "    except Exception as e:\n        print(type(e).__name__, e, flush=True)\n"
            "    sys.stdin.readline()\n")
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    child = subprocess.Popen([sys.executable, "-c", code, str(f)], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True, env=env)
    try:
        first = child.stdout.readline()
        assert first.startswith("KneenavError") and (
            f"in use by another kneenav process (pid {os.getpid()})" in first), first
        s.close()
        child.stdin.write("\n")
        child.stdin.flush()
        assert child.stdout.readline() == "opened\n"  # released
    finally:
        child.kill()
        child.wait()


def test_reopening_in_the_same_process_takes_over(tmp_path, atlas):
    f = tmp_path / "s.json"
    s = NavigationSession(atlas, "right", f)
    other = sim.Atlas(atlas.surface.transformed(np.diag([1.01, 1.01, 1.01, 1.0])),
                      atlas.landmarks, "other")
    with pytest.raises(KneenavError, match="atlas"):  # a failed reopen leaves s writing
        NavigationSession.open(f, other)
    with pytest.raises(KneenavError, match="already exists"):
        NavigationSession(atlas, "right", f)
    s.add_points("anterior", np.ones((1, 3)))
    r = NavigationSession.open(f, atlas)
    with pytest.raises(KneenavError, match="reopened by another NavigationSession"):
        s.add_points("anterior", np.ones((1, 3)))
    r.add_points("anterior", np.ones((2, 3)))
    r.close()
    with pytest.raises(KneenavError, match="was closed"):
        r.add_points("anterior", np.ones((1, 3)))
    assert NavigationSession.open(f, atlas).n_points == 3


def test_save_elsewhere_moves_the_file_and_its_lock(tmp_path, atlas):
    s = NavigationSession(atlas, "right", tmp_path / "a.json")
    s.add_points("anterior", np.ones((2, 3)))
    s.save(tmp_path / "b.json")
    s.add_points("anterior", np.ones((1, 3)))
    NavigationSession.open(tmp_path / "a.json", atlas).close()  # a.json is free again
    s.close()
    assert NavigationSession.open(tmp_path / "b.json", atlas).n_points == 3


def test_stale_temporary_files_are_removed_on_open_only_ours(tmp_path, atlas):
    f = tmp_path / "session.json"
    NavigationSession(atlas, "right", f).close()
    ours = [tmp_path / f"session.json.{c * 8}.tmp" for c in "ab_"]
    theirs = [tmp_path / "other.json.abcdefgh.tmp", tmp_path / "session.json.notours.tmp",
              tmp_path / "session.json.abcdefgh.tmp.bak"]
    for p in ours + theirs:
        p.write_text("{")
    NavigationSession.open(f, atlas).close()
    assert [p.exists() for p in ours] == [False] * 3
    assert all(p.exists() for p in theirs)


def _damaged(tmp_path, atlas, edit) -> str:
    f = tmp_path / "s.json"
    if not f.exists():
        s = NavigationSession(atlas, "right", f)
        s.add_landmark("knee_center", [1.0, 2.0, 3.0])
        s.add_points("anterior", np.ones((2, 3)))
        s.close()
        NavigationSession.open(f, atlas).close()  # everything in the snapshot
        (tmp_path / "good.json").write_text(f.read_text())
    d = json.loads((tmp_path / "good.json").read_text())
    text = edit(d)
    if isinstance(text, bytes):
        f.write_bytes(text)
    else:
        f.write_text(text if isinstance(text, str) else json.dumps(d))
    with pytest.raises(KneenavError) as e:
        NavigationSession.open(f, atlas)
    return str(e.value)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(format_version="x"), "format_version 'x' is not a positive integer"),
    (lambda d: d.update(format_version=None), "format_version None"),
    (lambda d: d.update(format_version=True), "format_version True"),
    (lambda d: d.update(format_version=3), "newer session format"),
    (lambda d: d.update(atlas=[1]), "'atlas' is not an object"),
    (lambda d: d.update(landmarks=[1, 2]), "'landmarks' is list, not an object"),
    (lambda d: d.update(regions="x"), "'regions' is str, not an object"),
    (lambda d: d.update(events={}), "'events' is dict, not a list"),
    (lambda d: d["regions"]["anterior"].update(n=float("inf")), "point count"),
    (lambda d: d["regions"]["anterior"].update(n=3), "holds 2 points, not 3"),
    (lambda d: d["regions"]["anterior"].update(f64le="AAA*"), "not base64"),
    (lambda d: d["regions"]["anterior"].update(f64le="A" * 32), "holds 1 points, not 2"),
    (lambda d: d["regions"]["anterior"].update(f64le=5), "'f64le' (or 'xyz') string"),
    (lambda d: d["regions"].update(anterior={"n": 2, "xyz": "1 2 x 4 5 6"}), "not numbers"),
    (lambda d: d["regions"].update(anterior={"n": 2, "xyz": "1 2 nan 4 5 6"}), "NaN"),
    (lambda d: d["regions"].update(anterior={"n": 3, "xyz": "1 2 3 4 5 6"}), "not 3"),
    (lambda d: d["regions"].update(tibia=d["regions"]["anterior"]), "unknown region 'tibia'"),
    (lambda d: d["landmarks"].update(knee_center=[float("nan"), 0, 0]), "NaN"),
    (lambda d: d["landmarks"].update(nose=[0, 0, 0]), "unknown landmark 'nose'"),
    (lambda d: d["landmarks"].update(knee_center="here"), "knee_center"),
    (lambda d: d.update(side="up"), "side must be"),
    (lambda d: d.update(revision=-1), "revision -1"),
    (lambda d: d.update(revision="7"), "revision '7'"),
    (lambda d: d.update(pivot={"rms_mm": 1}), "damaged session file"),
    (lambda d: d.update(registration={"transform": 5}), "damaged session file"),
    (lambda d: d.update(registration_info={"n_points": "many"}), "n_points 'many'"),
    (lambda d: "[" * 100_000, "not valid JSON"),
    (lambda d: '{"format": ' + "9" * 5000 + "}", "not valid JSON"),
    (lambda d: b"\xff\xfe", "not valid JSON"),
])
def test_damaged_session_files_are_refused_with_a_reason(tmp_path, atlas, edit, message):
    assert message in _damaged(tmp_path, atlas, edit)


def test_refused_open_releases_the_file(tmp_path, atlas):
    f = tmp_path / "s.json"
    NavigationSession(atlas, "right", f).close()
    f.write_text(json.dumps(dict(json.loads(f.read_text()), format_version="x")))
    with pytest.raises(KneenavError):
        NavigationSession.open(f, atlas)
    assert os.path.realpath(f.with_name("s.json.lock")) not in jn._HELD
    with pytest.raises(KneenavError, match="file not found"):
        NavigationSession.open(tmp_path / "missing.json", atlas)
    assert not (tmp_path / "missing.json.lock").exists()


def test_a_dropped_session_releases_its_file(tmp_path, atlas):
    f = tmp_path / "s.json"
    s = NavigationSession(atlas, "right", f)
    s.add_points("anterior", np.ones((2, 3)))
    fd = os.open(f.with_name("s.json.lock"), os.O_RDWR)
    try:
        with pytest.raises(BlockingIOError):  # a second open file: held
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        del s  # never closed: garbage collection releases the lock
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    finally:
        os.close(fd)
