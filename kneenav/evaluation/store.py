"""Append-only JSONL result store: every finished registration is on disk as it completes.

One JSON object per line, each written with a single ``write`` of the complete line,
flushed and ``fsync``-ed before the next. An interrupted write (Ctrl-C, power loss) can
only leave an incomplete *last* line; opening the store drops it (truncating the file to
the last complete line), so the file is never corrupt and a re-run redoes only that one
record. Records are keyed by their ``key`` field; a key already present is skipped. Studies also
store a configuration ``fingerprint`` in every record and refuse to resume from records of
another configuration (:func:`kneenav.evaluation.runner.check_resumable`).
Floats round-trip exactly (Python's shortest repr), so results re-read from the store
equal the computed ones bit for bit.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from ..errors import KneenavError

__all__ = ["ResultStore"]


def _clean(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if hasattr(v, "item") and not isinstance(v, (str, bytes)):  # numpy scalar
        return _clean(v.item())
    return v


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
        end = data.rfind(b"\n") + 1
        if end < len(data):  # an interrupted final write: drop it
            with open(self.path, "r+b") as fh:
                fh.truncate(end)
                fh.flush()
                os.fsync(fh.fileno())
            data = data[:end]
        for i, line in enumerate(data.splitlines()):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as exc:
                raise KneenavError(
                    f"{self.path}: line {i + 1} is not valid JSON ({exc}); the file was edited "
                    "by hand or by another program: fix or delete that line"
                ) from None
            self._records[str(rec["key"])] = rec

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
        line = json.dumps(_clean(record), separators=(",", ":"), allow_nan=False) + "\n"
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(line)
            fh.flush()
            os.fsync(fh.fileno())
        self._records[key] = json.loads(line)
        return True

    def extend(self, records) -> int:
        return sum(self.append(r) for r in records)
