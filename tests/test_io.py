"""Writers in kneenav.io: strict JSON and the files' permissions."""

from __future__ import annotations

import json
import os
import stat

import numpy as np

from kneenav.evaluation.store import ResultStore
from kneenav.io import json_ready, json_text, read_json, write_json_atomic


def test_json_is_strict_nan_and_infinity_become_null():
    obj = {"a": float("nan"), "b": np.float64("inf"), "c": [1.5, np.nan, -np.inf],
           "d": np.arange(3), "e": (np.int64(2), np.float32(0.5)), "f": "text", "g": None}
    text = json_text(obj)
    assert "NaN" not in text and "Infinity" not in text
    back = json.loads(text)
    assert back == {"a": None, "b": None, "c": [1.5, None, None], "d": [0, 1, 2],
                    "e": [2, 0.5], "f": "text", "g": None}
    assert json_ready([np.inf, -np.inf], infinity="inf") == ["inf", "-inf"]


def test_write_json_atomic_writes_strict_json(tmp_path):
    p = tmp_path / "r.json"
    write_json_atomic(p, {"gap_mm": float("nan"), "T": np.eye(2)})
    assert read_json(p) == {"gap_mm": None, "T": [[1.0, 0.0], [0.0, 1.0]]}


def test_written_files_follow_the_umask_not_0600(tmp_path):
    old = os.umask(0o022)
    try:
        write_json_atomic(tmp_path / "a.json", {"x": 1})
        os.umask(0o077)
        write_json_atomic(tmp_path / "b.json", {"x": 1})
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == 0o644
    assert stat.S_IMODE((tmp_path / "b.json").stat().st_mode) == 0o600
    assert os.umask(old) == old  # the umask is left as it was


def test_store_keeps_infinity_as_text(tmp_path):
    store = ResultStore(tmp_path / "r.jsonl")
    store.append({"key": "k", "v": float("inf"), "w": float("nan")})
    line = (tmp_path / "r.jsonl").read_text()
    assert json.loads(line) == {"key": "k", "v": "inf", "w": None}
