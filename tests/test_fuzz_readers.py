"""Property-based: Surface from any arrays, every reader on generated and damaged files.

Every outcome is a KneenavError or a result that passes its checks (finite N x 3 points,
a mesh whose faces index its vertices, landmarks that rebuild). Profiles: tests/conftest.py
(``--hypothesis-profile=long`` for >= 10,000 cases per test).
"""

from __future__ import annotations

import functools
import json
import tempfile
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from fuzz_outcomes import outcome  # noqa: E402
from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

import kneenav  # noqa: E402
from kneenav.anatomy.files import read_landmarks, write_landmarks  # noqa: E402
from kneenav.anatomy.landmarks import FemurLandmarks  # noqa: E402
from kneenav.io import read_json, read_mesh, read_points, write_points  # noqa: E402
from kneenav.surface import Surface, robust_extent_mm  # noqa: E402


@functools.lru_cache(maxsize=1)
def _atlas_landmarks() -> FemurLandmarks:
    return kneenav.load_default_atlas().landmarks


# --------------------------------------------------------------------------- checks
def _valid_surface(s: Surface) -> None:
    assert isinstance(s, Surface)
    assert s.vertices.dtype == float and s.vertices.ndim == 2 and s.vertices.shape[1] == 3
    assert np.isfinite(s.vertices).all() and len(s.faces) > 0
    assert s.faces.min() >= 0 and s.faces.max() < len(s.vertices)
    assert robust_extent_mm(s.vertices[np.unique(s.faces)]) >= 1.0
    d = s.closest(s.vertices[s.faces[0]].mean(axis=0)[None]).distances
    assert np.isfinite(d).all()


def _valid_points(P) -> None:
    assert isinstance(P, np.ndarray) and P.dtype == float
    assert P.ndim == 2 and P.shape[1] == 3 and len(P) > 0 and np.isfinite(P).all()


def _valid_mesh(m) -> None:
    assert len(m.faces) > 0 and m.faces.min() >= 0 and m.faces.max() < len(m.vertices)
    outcome("read_mesh->Surface", lambda: Surface.from_mesh(m), _valid_surface)


def _valid_landmarks(lm) -> None:
    assert isinstance(lm, FemurLandmarks) and lm.side in ("left", "right")
    assert lm.geometric_side() in (None, lm.side)
    assert np.isfinite(lm.frame()).all()
    assert lm.ml_width_mm > 0 and lm.ap_depth_mm > 0


# --------------------------------------------------------------------------- Surface
_scalars = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6),
    st.text(max_size=3), st.none(), st.booleans(), st.complex_numbers(max_magnitude=1e3),
)
_rows = st.lists(st.one_of(_scalars, st.lists(_scalars, max_size=3)), max_size=4)
_junk = st.one_of(
    st.lists(_rows, max_size=6), st.dictionaries(st.text(max_size=3), _scalars, max_size=3),
    _scalars, st.binary(max_size=8),
)
_coords = hnp.arrays(
    dtype=st.sampled_from([np.float64, np.float32, np.int32, np.complex128, np.bool_]),
    shape=st.tuples(st.integers(0, 12), st.sampled_from([2, 3, 3, 3, 4])),
)


@st.composite
def _mesh_arrays(draw):
    n = draw(st.integers(3, 12))
    V = draw(hnp.arrays(np.float64, (n, 3), elements=st.one_of(
        st.floats(-500, 500), st.sampled_from([0.0, np.nan, np.inf, 1e-3, 1e300]))))
    F = draw(hnp.arrays(np.int64, (draw(st.integers(0, 10)), 3),
                        elements=st.integers(-1, n)))
    return V, F


@given(st.one_of(_junk, _coords), st.one_of(_junk, _coords))
def test_surface_from_junk(V, F):
    outcome("Surface(junk)", lambda: Surface(V, F), _valid_surface)


@given(_mesh_arrays(), st.sampled_from([None, True, False]))
def test_surface_from_arrays(VF, drop):
    V, F = VF
    outcome("Surface(arrays)", lambda: Surface(V, F, drop_degenerate=drop), _valid_surface)


# --------------------------------------------------------------------------- files
@functools.lru_cache(maxsize=1)
def _workdir() -> Path:
    return Path(tempfile.mkdtemp(prefix="kneenav_fuzz_"))


@functools.lru_cache(maxsize=1)
def _seeds() -> dict:
    """Valid small files of every kind a reader takes, as bytes."""
    import trimesh

    d = _workdir()
    out = {}
    ico = trimesh.creation.icosphere(subdivisions=1, radius=30.0)
    for name, kw in (("m.obj", {}), ("m.off", {}), ("m.ply", {"encoding": "ascii"}),
                     ("b.ply", {}), ("m.stl", {}), ("a.stl", {"file_type": "stl_ascii"})):
        ico.export(d / name, **kw)
        out[name] = (d / name).read_bytes()
    write_points(d / "p.csv", np.random.default_rng(0).normal(size=(4, 3)) * 50)
    out["p.csv"] = (d / "p.csv").read_bytes()
    out["p.txt"] = b"# stylus\n1 2 3\n4.5 -6 7e1\n"
    out["p.fcsv"] = (b"# CoordinateSystem = LPS\n# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,"
                     b"label,desc,associatedNodeID\nvtk_1,1,2,3,0,0,0,1,1,1,0,F-1,,\n")
    lm = _atlas_landmarks()
    for ext in ("json", "csv", "mrk.json"):
        out[f"lm.{ext}"] = write_landmarks(lm, d / f"lm.{ext}").read_bytes()
    out["p.mrk.json"] = out["lm.mrk.json"]
    return out


_READERS = {
    "m.obj": (read_mesh, _valid_mesh), "m.off": (read_mesh, _valid_mesh),
    "m.ply": (read_mesh, _valid_mesh), "b.ply": (read_mesh, _valid_mesh),
    "m.stl": (read_mesh, _valid_mesh), "a.stl": (read_mesh, _valid_mesh),
    "p.csv": (read_points, _valid_points), "p.txt": (read_points, _valid_points),
    "p.fcsv": (read_points, _valid_points), "p.mrk.json": (read_points, _valid_points),
    "lm.json": (read_landmarks, _valid_landmarks), "lm.csv": (read_landmarks, _valid_landmarks),
    "lm.mrk.json": (read_landmarks, _valid_landmarks),
}
_TOKENS = [b"\n", b",", b" ", b"-", b".", b"e", b"nan", b"inf", b"1e999", b"9" * 30, b"\x00",
           b"\xff", b"{", b"}", b"[", b"]", b'"', b"null", b"f ", b"v ", b"3 ", b"end_header"]


@st.composite
def _damaged(draw, data: bytes) -> bytes:
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["truncate", "delete", "insert", "replace", "duplicate"]))
        n = len(data)
        i = draw(st.integers(0, n))
        j = draw(st.integers(i, min(n, i + 40)))
        if op == "truncate":
            data = data[:i]
        elif op == "delete":
            data = data[:i] + data[j:]
        elif op == "duplicate":
            data = data[:j] + data[i:j] + data[j:]
        else:
            tok = draw(st.one_of(st.sampled_from(_TOKENS), st.binary(min_size=1, max_size=4)))
            data = data[:i] + tok + (data[i:] if op == "insert" else data[j:])
    return data


@pytest.mark.parametrize("name", sorted(_READERS))
@given(data=st.data())
def test_readers_on_damaged_files(name, data):
    reader, check = _READERS[name]
    damaged = data.draw(_damaged(_seeds()[name]))
    f = _workdir() / f"fuzz_{name}"
    f.write_bytes(damaged)
    outcome(f"{reader.__name__}({name}, damaged)", lambda: reader(f), check)


@pytest.mark.parametrize("name", sorted(_READERS))
def test_readers_on_their_seeds(tmp_path, name):
    reader, check = _READERS[name]
    f = tmp_path / name
    f.write_bytes(_seeds()[name])
    check(reader(f))


_json_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.floats(), st.integers(), st.text(max_size=5)),
    lambda kids: st.one_of(st.lists(kids, max_size=4),
                           st.dictionaries(st.text(max_size=5), kids, max_size=4)),
    max_leaves=20,
)


@given(st.one_of(
    _json_values.map(json.dumps),
    st.text(max_size=60),
    st.integers(1, 200_000).map(lambda n: "[" * n),
    st.integers(1, 50_000).map(lambda n: "[" * n + "]" * n),
    st.integers(4000, 6000).map(lambda n: "9" * n),
    st.lists(st.sampled_from(['{"a":1', ',"a":2', "}", "[", "]", "NaN", "1e999", '"\\ud800"']),
             max_size=6).map("".join),
))
def test_read_json_on_any_text(text):
    f = _workdir() / "fuzz.json"
    f.write_text(text, errors="surrogatepass")
    outcome("read_json(text)", lambda: read_json(f), lambda _obj: None)


@given(_json_values)
def test_landmark_json_of_any_shape(doc):
    f = _workdir() / "fuzz_lm.json"
    f.write_text(json.dumps(doc))
    outcome("read_landmarks(any json)", lambda: read_landmarks(f), _valid_landmarks)


@given(st.dictionaries(
    st.sampled_from(["side", "hip_center", "knee_center", "ml_width_mm", "ap_depth_mm", "info",
                     "anatomic_axis_direction", "medial_epicondyle"]),
    st.one_of(_scalars, st.lists(_scalars, max_size=4), _json_values), max_size=4))
def test_landmark_fields_of_any_type(changes):
    base = _atlas_landmarks().to_dict()
    outcome("FemurLandmarks(any field)", lambda: FemurLandmarks.from_dict({**base, **changes}),
            _valid_landmarks)
