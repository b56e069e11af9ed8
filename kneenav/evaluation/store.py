"""Append-only JSONL result store: every finished registration is on disk as it completes.

One JSON object per line, each written with a single ``write`` of the complete line,
flushed and ``fsync``-ed before the next. An interrupted write (SIGKILL, power loss) can
only leave an incomplete *last* line; opening the store drops it with a warning (truncating
the file to the last complete record), so the file is never corrupt and a re-run redoes
only that one record. Any other damaged line (not JSON, not an object with a text
``key``) is a :class:`KneenavError` naming the file and line. Records are keyed by their
``key`` field; a key already present is skipped. Studies also store a configuration
``fingerprint`` in every record and refuse to resume from records of another configuration
(:func:`kneenav.evaluation.runner.check_resumable`).
Floats round-trip exactly (Python's shortest repr), so results re-read from the store
equal the computed ones bit for bit.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

from ..errors import KneenavError
from ..io import json_ready

__all__ = ["ResultStore", "write_parquet", "parquet_available", "PARQUET_HINT"]


def _parse(line: bytes) -> tuple[dict | None, str | None]:
    """One stored record, or None and what is wrong with the line."""
    try:
        rec = json.loads(line)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, huge ints, deep nesting
        return None, f"is not valid JSON ({str(exc)[:80]})"
    if not isinstance(rec, dict):
        return None, f"is a JSON {type(rec).__name__}, not a result record (an object)"
    if not isinstance(rec.get("key"), str) or not rec["key"]:
        return None, "is a record without a text \"key\""
    return rec, None


class ResultStore:
    """JSONL file of result records (dicts with a unique ``key``); see module doc."""

    def __init__(self, path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._records: dict[str, dict] = {}
        if self.path.exists():
            self._load()

    def _load(self) -> None:
        data = self.path.read_bytes()
        lines = data.split(b"\n")
        tail = lines.pop()  # b"" when the file ends with a newline
        records = {}
        for i, line in enumerate(lines):
            if line.strip():
                rec = self._record(line, i + 1)
                records[str(rec["key"])] = rec
        keep = len(data) - len(tail)
        if tail:
            try:
                json.loads(tail)
            except (ValueError, RecursionError):
                # not JSON at all: a write cut short by a crash or power loss
                warnings.warn(
                    f"{self.path}: ignoring an incomplete last line ({len(tail)} bytes, a write "
                    "interrupted by a crash); its record will be recomputed",
                    RuntimeWarning, stacklevel=3)
            else:  # a complete value whose newline is missing (edited by hand): keep it
                rec = self._record(tail, len(lines) + 1)
                records[str(rec["key"])] = rec
                with open(self.path, "ab") as fh:
                    fh.write(b"\n")
                    fh.flush()
                    os.fsync(fh.fileno())
                keep = len(data) + 1
        if keep < len(data):
            with open(self.path, "r+b") as fh:
                fh.truncate(keep)
                fh.flush()
                os.fsync(fh.fileno())
        self._records = records

    def _record(self, line: bytes, lineno: int) -> dict:
        rec, problem = _parse(line)
        if problem is not None:
            raise KneenavError(
                f"{self.path}: line {lineno} {problem}; the file was edited by hand or by "
                "another program: fix or delete that line (a re-run recomputes its record)"
            )
        return rec

    def __contains__(self, key: str) -> bool:
        return key in self._records

    def get(self, key: str, default=None) -> dict | None:
        """The stored record with ``key`` (``default`` when there is none)."""
        return self._records.get(str(key), default)

    def __len__(self) -> int:
        return len(self._records)

    def keys(self) -> set[str]:
        return set(self._records)

    def records(self) -> list[dict]:
        return list(self._records.values())

    def append(self, record: dict) -> bool:
        """Persist one record (durably) unless its key is already stored; True if written."""
        key = str(record["key"])
        if key in self._records:
            return False
        line = json.dumps(json_ready(record, infinity="inf"), separators=(",", ":"),
                          allow_nan=False) + "\n"
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(line)
            fh.flush()
            os.fsync(fh.fileno())
        self._records[key] = json.loads(line)
        return True

    def extend(self, records) -> int:
        return sum(self.append(r) for r in records)


PARQUET_HINT = "pip install kneenav[parquet]"


def parquet_available() -> bool:
    """True when pandas can write Parquet here (pyarrow, the ``parquet`` extra)."""
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        return False
    return True


def write_parquet(frame, path, required: bool | None = None) -> Path | None:
    """Write ``frame`` as Parquet next to its CSV when pyarrow is installed.

    ``required=None``: skip quietly without pyarrow (the CSV holds the same table) and
    return None; ``True``: a missing pyarrow is a :class:`KneenavError` saying how to
    install it; ``False``: never write Parquet.
    """
    if required is False:
        return None
    if not parquet_available():
        if required:
            raise KneenavError(f"writing {Path(path).name} needs pyarrow: {PARQUET_HINT} "
                               "(the CSV next to it holds the same table)")
        return None
    frame.to_parquet(path, index=False)
    return Path(path)
