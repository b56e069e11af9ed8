"""The JSONL result store: exact round trips, crash-torn last lines, damaged files."""

from __future__ import annotations

import json
import math

import pytest

from kneenav.errors import KneenavError
from kneenav.evaluation import ResultStore


def _store(tmp_path, *records):
    s = ResultStore(tmp_path / "r.jsonl")
    for r in records:
        s.append(r)
    return s


def test_records_round_trip_exactly(tmp_path):
    rec = {"key": "a", "x": 0.1 + 0.2, "nan": float("nan"), "big": 1e308, "inf": math.inf}
    s = _store(tmp_path, rec)
    assert not s.append(dict(rec))  # a key already stored is skipped
    again = ResultStore(s.path)
    assert again.keys() == {"a"}
    got = again.get("a")
    assert got["x"] == 0.1 + 0.2 and got["nan"] is None and got["inf"] == "inf"


def test_torn_last_line_is_dropped_with_a_warning(tmp_path):
    s = _store(tmp_path, {"key": "a", "v": 1}, {"key": "b", "v": 2})
    good = s.path.read_bytes()
    for torn in (b'{"key":"c","v":3.14', b"\x00\x00\x00", b'{"ke'):
        s.path.write_bytes(good + torn)
        with pytest.warns(RuntimeWarning, match="incomplete last line"):
            again = ResultStore(s.path)
        assert again.keys() == {"a", "b"}
        assert s.path.read_bytes() == good  # truncated to the last complete record
        again.append({"key": "c", "v": 3})  # appending afterwards gives a clean file
        assert ResultStore(s.path).keys() == {"a", "b", "c"}


def test_last_record_without_newline_is_kept(tmp_path):
    p = tmp_path / "r.jsonl"
    p.write_text('{"key":"a","v":1}\n{"key":"b","v":2}')
    s = ResultStore(p)
    assert s.keys() == {"a", "b"}
    s.append({"key": "c"})
    assert [json.loads(x)["key"] for x in p.read_text().splitlines()] == ["a", "b", "c"]


@pytest.mark.parametrize("line, problem", [
    ('["key", "a"]', "JSON list"),
    ('{"value": 1}', 'without a text "key"'),
    ('{"key": 5}', 'without a text "key"'),
    ('{"key": null}', 'without a text "key"'),
    ('"text"', "JSON str"),
    ("not json", "not valid JSON"),
    ("[" * 100000, "not valid JSON"),
    ('{"key": "x", "n": ' + "9" * 5000 + "}", "not valid JSON"),
])
@pytest.mark.parametrize("where", ["middle", "last"])
def test_damaged_lines_name_the_file_and_line(tmp_path, line, problem, where):
    p = tmp_path / "r.jsonl"
    lines = ['{"key":"a"}', line, '{"key":"b"}'] if where == "middle" else ['{"key":"a"}', line]
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(KneenavError, match=rf"r\.jsonl: line 2 .*{problem}.*fix or delete"):
        ResultStore(p)


def test_damaged_line_is_an_error_in_the_cli(tmp_path, capsys):
    from kneenav.cli import main

    out = tmp_path / "o"
    out.mkdir()
    (out / "results.jsonl").write_text('["not", "a", "record"]\n')
    code = main(["study", "cohort", "--manifest", str(tmp_path / "m.csv"), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error:")
    # the store is opened before the manifest: the damaged file is what is reported
    assert "results.jsonl: line 1" in err


def test_parquet_is_optional(tmp_path, monkeypatch):
    """Without pyarrow (the ``parquet`` extra) studies write CSV only, or refuse with the
    install hint when Parquet is required."""
    import builtins

    import pandas as pd

    from kneenav.evaluation import store as st

    df = pd.DataFrame({"a": [1.0, 2.0]})
    if st.parquet_available():
        assert st.write_parquet(df, tmp_path / "x.parquet") == tmp_path / "x.parquet"
        assert pd.read_parquet(tmp_path / "x.parquet").equals(df)
    real_import = builtins.__import__

    def no_pyarrow(name, *a, **k):
        if name == "pyarrow" or name.startswith("pyarrow."):
            raise ImportError("No module named 'pyarrow'")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_pyarrow)
    assert not st.parquet_available()
    assert st.write_parquet(df, tmp_path / "y.parquet") is None
    assert not (tmp_path / "y.parquet").exists()
    with pytest.raises(KneenavError, match=r"pip install kneenav\[parquet\]"):
        st.write_parquet(df, tmp_path / "y.parquet", required=True)
    assert st.write_parquet(df, tmp_path / "z.parquet", required=False) is None
