"""Crash-safe, append-only persistence of a navigation session file.

A session ``FILE`` is stored as

* ``FILE``          a JSON snapshot of the whole session (written atomically, fsync'd);
* ``FILE.journal``  one JSON line per change since that snapshot (``revision``, ``event``,
                    the top-level fields that changed, and new surface points appended to a
                    region), fsync'd before the change is acknowledged;
* ``FILE.lock``     an ``fcntl.flock`` lock naming the process that has the session open.

Surface points are stored per region as ``{"n": N, "f64le": BASE64}``: the N x 3 coordinates
(mm) as little-endian float64, base64-encoded (exact, and ~70x cheaper to write than text while
a burst of points waits for its reply); files of format 1 held ``"xyz"``, the exact reprs
separated by spaces, and are still read.

A change costs one short line and one fsync (a batch of changes shares one), not a rewrite
of the file. :meth:`Journal.compact` folds the journal into a new snapshot (on open, on
save, and when the journal grows past :data:`COMPACT_BYTES`). After a crash the replay
ignores a torn last line (a change never acknowledged); a damaged line before it, or a gap
in the revisions, is a :class:`KneenavError`. Journal lines already in the snapshot (a crash
between the two steps of a compaction) are skipped by their revision.

Only one process at a time may hold a session file; a second is refused with the holder's
pid. Within one process a newer :class:`Journal` on the same file takes the lock over once
it is activated (a session reopened successfully), and the older one refuses to write.
"""

from __future__ import annotations

import base64
import binascii
import errno
import fcntl
import json
import os
import re
import threading
import weakref
from pathlib import Path

import numpy as np

from ..errors import KneenavError
from ..io import fsync_dir as _fsync_dir
from ..io import write_text_atomic as _write_atomic

__all__ = ["Journal", "load_state", "replay", "points_record", "record_points", "COMPACT_BYTES",
           "MAX_EVENTS"]

#: compact (rewrite the snapshot, empty the journal) once the journal is this large
COMPACT_BYTES = 8 * 2**20
#: events a session file keeps (the most recent)
MAX_EVENTS = 200

#: lock path -> the Journal of this process holding it (a dropped Journal releases its lock)
_HELD: weakref.WeakValueDictionary = weakref.WeakValueDictionary()
_HELD_LOCK = threading.Lock()


def _loads(text, where: str):
    try:
        return json.loads(text)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, >4300-digit ints, nesting
        raise KneenavError(f"{where} is not valid JSON: {str(exc)[:200]}") from None


def points_record(P: np.ndarray) -> dict:
    """A region's points as stored: ``{"n": N, "f64le": base64 of the N x 3 float64s}``."""
    raw = np.ascontiguousarray(P, dtype="<f8").tobytes()
    return {"n": len(P), "f64le": base64.b64encode(raw).decode("ascii")}


def record_points(rec, where: str) -> np.ndarray:
    """The N x 3 points of a stored region record (``f64le``, or format 1's ``xyz`` text);
    a :class:`KneenavError` naming ``where`` when the record is damaged."""
    if not isinstance(rec, dict):
        raise KneenavError(f"{where} is not an object with a point count 'n' and its points")
    n = rec.get("n")
    if not isinstance(n, int) or isinstance(n, bool) or n < 0:
        raise KneenavError(f"{where} needs a point count 'n' and an 'f64le' (or 'xyz') string")
    if isinstance(rec.get("f64le"), str):
        try:
            raw = base64.b64decode(rec["f64le"], validate=True)
        except (binascii.Error, ValueError):
            raise KneenavError(f"{where} holds an 'f64le' string that is not base64") from None
        if len(raw) != 24 * n:
            raise KneenavError(f"{where} holds {len(raw) / 24:g} points, not {n}")
        return np.frombuffer(raw, dtype="<f8").astype(float).reshape(-1, 3)
    if not isinstance(rec.get("xyz"), str):
        raise KneenavError(f"{where} needs a point count 'n' and an 'f64le' (or 'xyz') string")
    try:
        P = np.array(rec["xyz"].split(), dtype=float)
    except ValueError:
        raise KneenavError(f"{where} holds text that is not numbers") from None
    if P.size != 3 * n:
        raise KneenavError(f"{where} holds {P.size / 3:g} points, not {n}")
    return P.reshape(-1, 3)


def _joined(old: dict, new: dict, where: str) -> dict:
    """Region record ``old`` with ``new``'s points appended: two well-formed ``f64le``
    records join as they are (24-byte points never pad base64: 32 characters each); any
    other pair is read, checked and written again."""
    if _plain_f64le(old) and _plain_f64le(new):
        return {"n": old["n"] + new["n"], "f64le": old["f64le"] + new["f64le"]}
    return points_record(np.vstack([record_points(old, where), record_points(new, where)]))


def _plain_f64le(rec) -> bool:
    """A region record of format 2 whose count matches its text (its base64 is checked
    when the joined record is read)."""
    n, text = rec.get("n"), rec.get("f64le")
    return (isinstance(n, int) and not isinstance(n, bool) and n >= 0
            and isinstance(text, str) and len(text) == 32 * n)


def _close_fds(fds: dict) -> None:
    for k in ("journal", "lock"):
        fd = fds.pop(k, None)
        if fd is not None:
            try:
                os.close(fd)
            except OSError:
                pass


class Journal:
    """The on-disk side of one session file: lock, snapshot, journal (see the module doc).

    Creating it takes the lock (a :class:`KneenavError` names the other process holding it)
    and removes this file's stale temporary snapshots left by a crash.
    """

    def __init__(self, path) -> None:
        self.path = Path(path)
        self.journal_path = self.path.with_name(self.path.name + ".journal")
        self.lock_path = self.path.with_name(self.path.name + ".lock")
        self._fds: dict = {}
        self._finalizer = weakref.finalize(self, _close_fds, self._fds)
        self._appended = self._synced = 0  # changes appended / known durable (counts)
        self._previous: Journal | None = None
        self.journal_bytes = 0
        if not self.path.parent.is_dir():  # as register/export: a typo'd folder is refused
            raise KneenavError(f"the folder of session file {self.path} does not exist: create "
                               f"{self.path.parent} first or fix the path")
        self._lock()
        self.removed_tmp = self._remove_stale_tmp()

    # ------------------------------------------------------------------ lock
    def _lock(self) -> None:
        key = os.path.realpath(self.lock_path)
        with _HELD_LOCK:
            old = _HELD.get(key)
            if old is not None and "lock" in old._fds:  # same process: share it until
                self._fds["lock"] = os.dup(old._fds["lock"])  # activate() takes it over
                self._previous = old
                return
            try:
                fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as exc:
                raise KneenavError(f"cannot create the lock file {self.lock_path}: "
                                   f"{exc.strerror}") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                holder = os.pread(fd, 200, 0).decode("ascii", "replace").strip() or "unknown"
                os.close(fd)
                if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                    raise KneenavError(f"cannot lock session file {self.path}: "
                                       f"{exc.strerror}") from None
                raise KneenavError(
                    f"session file {self.path} is in use by another kneenav process ({holder}); "
                    "stop that server first, or use another --session file"
                ) from None
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"pid {os.getpid()}\n".encode(), 0)
            self._fds["lock"] = fd
            _HELD[key] = self

    def activate(self) -> None:
        """Become this process's writer of the file: an older Journal of this process on it
        (a session reopened here) stops writing. Until then a failed open leaves it be."""
        key = os.path.realpath(self.lock_path)
        with _HELD_LOCK:
            old, self._previous = self._previous, None
            if old is not None and old is not self:
                old.revoke()
            _HELD[key] = self

    def revoke(self) -> None:
        """Stop writing: a newer Journal of this process took the file over."""
        _close_fds(self._fds)  # the lock stays held through the newer Journal's descriptor
        self._fds["revoked"] = True

    def close(self) -> None:
        """Release the lock (the files stay)."""
        key = os.path.realpath(self.lock_path)
        with _HELD_LOCK:
            if _HELD.get(key) is self:
                del _HELD[key]
            self._finalizer()

    @property
    def closed(self) -> bool:
        return "lock" not in self._fds

    def _check_open(self) -> None:
        if self._fds.get("revoked"):
            raise KneenavError(f"session file {self.path} was reopened by another "
                               "NavigationSession in this process; use that one")
        if self.closed:
            raise KneenavError(f"session file {self.path} is closed")

    def _remove_stale_tmp(self) -> list[Path]:
        """Temporary snapshots of this file left by a crash (we hold the lock, so no live
        kneenav writer owns them)."""
        pat = re.compile(re.escape(self.path.name) + r"\.[A-Za-z0-9_]{8}\.tmp")
        removed = []
        try:
            names = os.listdir(self.path.parent)
        except OSError:
            return removed
        for name in names:
            p = self.path.parent / name
            if pat.fullmatch(name) and p.is_file() and not p.is_symlink():
                try:
                    p.unlink()
                    removed.append(p)
                except OSError:
                    pass
        return removed

    # ------------------------------------------------------------------ read
    def exists(self) -> bool:
        return self.path.exists() or self.journal_path.exists()

    def read(self) -> tuple[dict, list[dict]]:
        """The snapshot and the journal records after it (a torn last line dropped)."""
        return _read(self.path, self.journal_path)

    # ------------------------------------------------------------------ write
    def compact(self, state: dict) -> None:
        """Write ``state`` as the new snapshot, then empty the journal."""
        self._check_open()
        _write_atomic(self.path, json.dumps(state, indent=1))
        fd = self._fds.pop("journal", None)
        if fd is not None:
            os.close(fd)
        fd = os.open(self.journal_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND,
                     0o644)
        self._fds["journal"] = fd
        os.fsync(fd)
        _fsync_dir(self.path.parent)
        self.journal_bytes = 0
        self._synced = self._appended

    def append(self, record: dict) -> None:
        """Append one change (durable after :meth:`sync`)."""
        self._check_open()
        if "journal" not in self._fds:
            raise KneenavError(f"session file {self.path} has no snapshot yet")
        data = (json.dumps(record, separators=(",", ":")) + "\n").encode("utf-8")
        view = memoryview(data)
        while view:
            n = os.write(self._fds["journal"], view)
            view = view[n:]
        self.journal_bytes += len(data)
        self._appended += 1

    def sync(self) -> None:
        """Make every appended change durable (one fsync for all of them)."""
        target = self._appended
        if target > self._synced and "journal" in self._fds:
            os.fdatasync(self._fds["journal"])
            self._synced = max(self._synced, target)

    def sync_started(self):
        """Start making every change appended so far durable in a background thread (on a
        duplicate of the descriptor, so a compaction meanwhile is safe); returns ``wait()``,
        which returns once they are on disk or raises what the fsync raised. Changes
        appended after this call are left to a later sync."""
        target = self._appended
        if target <= self._synced or "journal" not in self._fds:
            return lambda: None
        fd = os.dup(self._fds["journal"])
        box: dict = {}

        def run() -> None:
            try:
                os.fdatasync(fd)
            except BaseException as exc:  # handed to wait()
                box["exc"] = exc
            finally:
                os.close(fd)

        t = threading.Thread(target=run, name="kneenav-journal-sync", daemon=True)
        t.start()

        def wait() -> None:
            t.join()
            if "exc" in box:
                raise box["exc"]
            self._synced = max(self._synced, target)

        return wait


def _read(path: Path, journal_path: Path) -> tuple[dict, list[dict]]:
    """The snapshot and the journal records after it (a torn last line dropped)."""
    if not path.is_file():
        what = "only its journal exists" if journal_path.exists() else "file not found"
        raise KneenavError(f"{path} is not a session file ({what})")
    try:
        text = path.read_text(encoding="utf-8")
        raw = journal_path.read_bytes() if journal_path.is_file() else b""
    except UnicodeDecodeError:
        raise KneenavError(f"{path} is not valid JSON (not UTF-8 text)") from None
    except OSError as exc:
        raise KneenavError(f"cannot read session file {path}: {exc.strerror}") from None
    snap = _loads(text, str(path))
    records = []
    if raw:
        *complete, tail = raw.split(b"\n")
        for i, line in enumerate(complete):  # ``tail``: b"" or a line torn by a crash
            try:
                rec = json.loads(line.decode("utf-8"))
                if not isinstance(rec, dict):
                    raise ValueError("not a JSON object")
            except (ValueError, RecursionError) as exc:
                if i == len(complete) - 1 and not tail:  # torn: never acknowledged
                    break
                raise KneenavError(
                    f"{journal_path} line {i + 1} is damaged ({str(exc)[:100]}); "
                    "the session cannot be restored past it"
                ) from None
            records.append(rec)
    return snap, records


def replay(snapshot: dict, records: list[dict], where: str = "session file") -> dict:
    """The session dict after applying journal ``records`` to ``snapshot`` (not modified)."""
    if not isinstance(snapshot, dict):
        raise KneenavError(f"{where}: the snapshot is not a JSON object")
    d = dict(snapshot)
    regions = d.get("regions")
    d["regions"] = dict(regions) if isinstance(regions, dict) else regions
    if not isinstance(d.get("events", []), list):
        raise KneenavError(f"{where} is a damaged session file: 'events' is "
                           f"{type(d['events']).__name__}, not a list")
    d["events"] = list(d.get("events", []))
    for i, rec in enumerate(records):
        rev, cur = rec.get("revision"), d.get("revision")
        if not (isinstance(rev, int) and isinstance(cur, int)) or isinstance(rev, bool):
            raise KneenavError(f"{where}: journal line {i + 1} has no integer revision")
        if rev <= cur:
            continue  # already in the snapshot (crash during a compaction)
        if rev != cur + 1:
            raise KneenavError(f"{where}: journal line {i + 1} jumps from revision {cur} to {rev}")
        try:
            d.update(rec.get("set") or {})
            regs = d["regions"]
            for name, r in (rec.get("regions") or {}).items():
                if r is None:
                    regs.pop(name, None)
                else:
                    regs[name] = r
            for name, r in (rec.get("append") or {}).items():
                old = regs.get(name)
                if old is None:
                    regs[name] = dict(r)
                else:
                    regs[name] = _joined(old, r, f"{where}: journal line {i + 1}, region {name}")
        except (AttributeError, KeyError, TypeError, ValueError) as exc:
            raise KneenavError(f"{where}: journal line {i + 1} is damaged: {exc!r}") from None
        d["events"] = (d["events"] + [str(rec.get("event", ""))])[-MAX_EVENTS:]
        d["revision"] = rev
    return d


def load_state(path) -> dict:
    """The session file's current content (snapshot + journal) as one dict, read without
    taking the lock (for inspection; a live server may append meanwhile)."""
    p = Path(path)
    snap, records = _read(p, p.with_name(p.name + ".journal"))
    return replay(snap, records, str(p))
