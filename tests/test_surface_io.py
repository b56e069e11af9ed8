"""Surface validation, exact closest points, and file reading."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import trimesh
from conftest import femur_path
from hypothesis import given, settings
from hypothesis import strategies as st

from kneenav import KneenavError, Surface
from kneenav.io import read_mesh, read_points, write_points


def test_closest_points_are_exact(atlas_surface):
    rng = np.random.default_rng(0)
    V = atlas_surface.vertices
    q = V[rng.choice(len(V), 200)] + rng.normal(scale=3.0, size=(200, 3))
    cp = atlas_surface.closest(q)
    ref_pts, ref_d, ref_tri = trimesh.proximity.closest_point(atlas_surface.mesh, q)
    np.testing.assert_allclose(cp.distances, ref_d, atol=1e-6)
    np.testing.assert_allclose(cp.points, ref_pts, atol=1e-5)
    # exact beats nearest vertex: the vertex is farther for most queries
    vd = np.linalg.norm(V[atlas_surface.mesh.kdtree.query(q)[1]] - q, axis=1)
    assert (vd >= cp.distances - 1e-9).all() and np.mean(vd - cp.distances) > 0.05
    np.testing.assert_allclose(np.linalg.norm(cp.normals, axis=1), 1.0, atol=1e-9)


def test_signed_distance_inside_outside(atlas_surface):
    V, N = atlas_surface.vertices[:50], atlas_surface.vertex_normals[:50]
    out = atlas_surface.signed_distance(V + 2.0 * N)
    inside = atlas_surface.signed_distance(V - 0.5 * N)
    assert (out > 1.0).all() and (inside < 0).all()


def test_signed_distance_matches_libigl_pseudonormal(atlas_surface):
    import igl

    rng = np.random.default_rng(4)
    V = atlas_surface.vertices
    q = V[rng.choice(len(V), 300)] + rng.normal(scale=1.5, size=(300, 3))
    ref, _, _, _ = igl.signed_distance(q, V, atlas_surface.faces,
                                       sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
    np.testing.assert_allclose(atlas_surface.signed_distance(q), ref, atol=1e-6)


def test_transformed_surface_keeps_orientation(atlas_surface):
    M = np.diag([-1.0, 1.0, 1.0, 1.0])
    mirrored = atlas_surface.transformed(M)
    assert mirrored.mesh.volume > 0
    np.testing.assert_allclose(mirrored.mesh.volume, atlas_surface.mesh.volume, rtol=1e-9)


def test_mesh_errors(tmp_path):
    box = trimesh.creation.box(extents=[40, 50, 400])
    with pytest.raises(KneenavError, match="no vertices"):
        Surface(np.zeros((0, 3)), np.zeros((0, 3), int))
    with pytest.raises(KneenavError, match="no triangles"):
        Surface(box.vertices, np.zeros((0, 3), int))
    V = box.vertices.copy()
    V[0, 0] = np.nan
    with pytest.raises(KneenavError, match="NaN"):
        Surface(V, box.faces)
    with pytest.raises(KneenavError, match="metres"):
        Surface(box.vertices / 1000.0, box.faces)
    F = box.faces.copy()
    F[:4, 1] = F[:4, 0]  # 4 of 12 triangles collapse
    with pytest.raises(KneenavError, match="degenerate"):
        Surface(box.vertices, F)
    assert Surface(box.vertices, F, drop_degenerate=True).dropped_degenerate == 4
    with pytest.raises(KneenavError, match="do not exist"):
        Surface(box.vertices, box.faces + 100)
    with pytest.raises(KneenavError, match="not found"):
        Surface.load(tmp_path / "none.stl")
    broken = tmp_path / "broken.stl"
    broken.write_text("solid nonsense\n this is not an stl\n")
    with pytest.raises(KneenavError):
        Surface.load(broken)


def test_real_femur_with_a_sliver_loads(femur_dir):
    s = Surface.load(femur_path("MC22_femur_l.ply"))
    assert s.dropped_degenerate == 1 and 400 < s.extent_mm < 500


def test_points_files(tmp_path):
    pts = np.random.default_rng(0).normal(size=(7, 3)) * 20
    write_points(tmp_path / "p.csv", pts)
    np.testing.assert_allclose(read_points(tmp_path / "p.csv"), pts, atol=1e-6)
    (tmp_path / "p.txt").write_text("# stylus\n1 2 3\n4 5 6\n\n7 8 9\n")
    assert read_points(tmp_path / "p.txt").shape == (3, 3)
    (tmp_path / "bad.txt").write_text("1 2 3\n4 5\n")
    with pytest.raises(KneenavError, match="expected 3 values"):
        read_points(tmp_path / "bad.txt")
    (tmp_path / "nan.txt").write_text("1 2 3\nnan 5 6\n")
    with pytest.raises(KneenavError, match="NaN"):
        read_points(tmp_path / "nan.txt")
    (tmp_path / "empty.txt").write_text("x,y,z\n")
    with pytest.raises(KneenavError, match="no points"):
        read_points(tmp_path / "empty.txt")
    with pytest.raises(KneenavError, match="not found"):
        read_points(tmp_path / "nope.csv")


# ----------------------------------------------------------------- issue 8.2: STL and round trips
@pytest.fixture(scope="module")
def femur_l_round_trips(tmp_path_factory):
    """MC22_femur_l written by trimesh as STL, OBJ, OFF and (ASCII) PLY."""
    src = femur_path("MC22_femur_l.ply")
    raw = trimesh.load(src, process=False)
    d = tmp_path_factory.mktemp("round_trip")
    out = {"ply": src}
    for ext in ("stl", "obj", "off"):
        raw.export(d / f"femur.{ext}")
        out[ext] = d / f"femur.{ext}"
    raw.export(d / "femur_ascii.ply", encoding="ascii")
    out["ascii ply"] = d / "femur_ascii.ply"
    raw.export(d / "femur_ascii.stl", file_type="stl_ascii")
    out["ascii stl"] = d / "femur_ascii.stl"
    return raw, out


def test_indexed_formats_keep_their_vertex_order(femur_l_round_trips):
    raw, files = femur_l_round_trips
    for kind in ("ply", "obj", "off", "ascii ply"):
        s = Surface.load(files[kind])
        assert len(s.vertices) == len(raw.vertices), kind
        np.testing.assert_allclose(s.vertices, raw.vertices, atol=1e-6, err_msg=kind)


@pytest.mark.parametrize("kind", ["stl", "ascii stl", "obj", "off", "ascii ply"])
def test_round_trip_loads_closed(femur_l_round_trips, kind):
    raw, files = femur_l_round_trips
    mesh = read_mesh(files[kind])
    assert mesh.is_watertight, f"{kind} loads as an open surface"
    assert len(mesh.vertices) == len(raw.vertices) and len(mesh.faces) == len(raw.faces)


@pytest.mark.parametrize("kind", ["stl", "obj", "off"])
def test_round_trip_gives_the_same_landmarks(femur_l_round_trips, kind):
    from kneenav.anatomy import detect_landmarks
    from kneenav.anatomy.landmarks import POINT_FIELDS

    _raw, files = femur_l_round_trips
    ref = _ply_landmarks(files["ply"])
    lm = detect_landmarks(Surface.load(files[kind]))
    for n in POINT_FIELDS:
        assert np.linalg.norm(getattr(lm, n) - getattr(ref, n)) < 0.1, (kind, n)


@functools.lru_cache(maxsize=1)
def _ply_landmarks(path):
    from kneenav.anatomy import detect_landmarks

    return detect_landmarks(Surface.load(path))


def test_load_atlas_from_stl(femur_l_round_trips):
    from kneenav.atlas import load_atlas

    _raw, files = femur_l_round_trips
    atlas = load_atlas(files["stl"])
    assert atlas.landmarks.side == "left" and len(atlas.surface.vertices) == 19776


def test_merge_duplicate_vertices_merges_only_duplicates():
    from kneenav.io import merge_duplicate_vertices

    box = trimesh.creation.box(extents=[10, 20, 30])
    soup = trimesh.Trimesh(box.vertices[box.faces].reshape(-1, 3),
                           np.arange(3 * len(box.faces)).reshape(-1, 3), process=False)
    merged = merge_duplicate_vertices(soup)
    assert len(merged.vertices) == 8 and merged.is_watertight
    np.testing.assert_allclose(merged.vertices[merged.faces], soup.vertices[soup.faces])
    assert merge_duplicate_vertices(box) is box


def _merged_by_sorting(mesh):
    """merge_duplicate_vertices as it was before its hash pre-check (np.unique only)."""
    V, F = np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)
    _u, first, inverse = np.unique(V, axis=0, return_index=True, return_inverse=True)
    if len(first) == len(V):
        return V, F
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return V[first[order]], rank[inverse.reshape(-1)][F]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(*[st.sampled_from([0.0, -0.0, 1.0, 2.5, -3.0])] * 3),
                min_size=3, max_size=40), st.randoms(use_true_random=False))
def test_merging_is_the_same_with_the_hash_look_first(rows, rnd):
    """The duplicate look (pandas' hash) merges exactly what np.unique merges, -0.0 == 0.0."""
    from kneenav.io import merge_duplicate_vertices

    V = np.array(rows, dtype=float)
    F = np.array([rnd.sample(range(len(V)), 3) for _ in range(len(V))])
    mesh = trimesh.Trimesh(V, F, process=False)
    got = merge_duplicate_vertices(mesh)
    want_V, want_F = _merged_by_sorting(mesh)
    assert np.array_equal(got.vertices, want_V) and np.array_equal(got.faces, want_F)
    assert (got is mesh) == (len(want_V) == len(V))


# ----------------------------------------------------------------- issue 9: bad input
@pytest.mark.parametrize("V,F,match", [
    ([[0, 0, 0], [1, 0]], [[0, 1, 1]], "equal length"),
    ({"a": 1}, [[0, 1, 2]], "dict"),
    ([["a", "b", "c"]] * 3, [[0, 1, 2]], "real numbers"),
    (np.eye(3) * (1 + 1j) * 50, [[0, 1, 2]], "complex"),
    (np.eye(3) * 50, [[0.0, 1.0, 2.0]], "integers"),
    (np.eye(3) * 50, None, "NoneType"),
    ([[0, 0, 0], [50, 0, 0], [0, 50, 0]], [[0, 1, 2], [0, 1]], "equal length"),
])
def test_bad_vertex_and_face_arrays(V, F, match):
    with pytest.raises(KneenavError, match=match):
        Surface(V, F)


def test_absurd_coordinates_refused():
    """Found by the long fuzz profile: 1e300 mm overflowed the degenerate-triangle test."""
    V = np.array([[1e300, 0, 0], [0, 0, 0], [0, 0, 0]])
    with pytest.raises(KneenavError, match="from the origin"):
        Surface(V, [[0, 1, 1]])
    box = trimesh.creation.box(extents=[40, 50, 400])
    with pytest.raises(KneenavError, match="units"):
        Surface(box.vertices + [2e6, 0, 0], box.faces)


def test_metres_with_a_stray_vertex_refused(femur_dir):
    s = Surface.load(femur_path("MC22_femur_l.ply"))
    V_m = s.vertices / 1000.0
    # an unreferenced stray vertex, and a spike triangle from the bone to the scanner origin
    V = np.vstack([V_m, [[500.0, 0.0, 0.0], [0.0, 0.0, -800.0]]])
    F = np.vstack([s.faces, [[0, 1, len(V) - 1]]])
    for faces in (s.faces, F):
        with pytest.raises(KneenavError, match="metres"):
            Surface(V, faces)
    box = trimesh.creation.box(extents=[40, 50, 400])
    assert Surface(np.vstack([box.vertices, [[1e6, 0, 0]]]), box.faces).dropped_degenerate == 0


def test_long_file_names_refused(tmp_path):
    long = tmp_path / ("f" * 300 + ".stl")
    for fn in (Surface.load, read_points, read_mesh):
        with pytest.raises(KneenavError, match="cannot be opened"):
            fn(long)
    from kneenav.io import output_file, read_json

    with pytest.raises(KneenavError, match="cannot be opened"):
        read_json(long)
    with pytest.raises(KneenavError, match="longer than the OS allows|cannot be written"):
        output_file(long)
    with pytest.raises(KneenavError, match="does not exist"):
        output_file(tmp_path / "nope" / "r.json")
    with pytest.raises(KneenavError, match="folder"):
        output_file(tmp_path)
    with pytest.raises(KneenavError, match="folder"):
        read_points(tmp_path)
    assert output_file(tmp_path / "ok.json") == tmp_path / "ok.json"


def test_json_bombs_refused(tmp_path):
    from kneenav.io import read_json

    f = tmp_path / "deep.json"
    f.write_text("[" * 100000)
    with pytest.raises(KneenavError, match="deep.json"):
        read_json(f)
    f.write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(KneenavError, match="nested too deeply"):
        read_json(f)
    f.write_text('{"n": ' + "9" * 5000 + "}")
    with pytest.raises(KneenavError, match="not valid JSON"):
        read_json(f)
    f.write_text('{"a": 1, "a": 2}')
    with pytest.raises(KneenavError, match="'a' appears twice"):
        read_json(f)
    f.write_bytes(b'{"a": "\xff"}')
    with pytest.raises(KneenavError, match="UTF-8"):
        read_json(f)


def test_points_header_rules(tmp_path):
    f = tmp_path / "p.csv"
    f.write_text("1O0.5,2,3\n4,5,6\n")  # a typo in the first row is not a header
    with pytest.raises(KneenavError, match="p.csv:1: not a number"):
        read_points(f)
    f.write_text("id,x,y,z\n1,10,20,30\n2,11,21,31\n")
    np.testing.assert_allclose(read_points(f), [[10, 20, 30], [11, 21, 31]])
    f.write_text("label,z,y,x,comment\nA,3,2,1,first\nB,6,5,4,\n")
    np.testing.assert_allclose(read_points(f), [[1, 2, 3], [4, 5, 6]])
    f.write_text("id,a,b,c,d\n1,2,3,4,5\n")
    with pytest.raises(KneenavError, match="none named x, y, z"):
        read_points(f)
    f.write_text("x,y,z\n1,,2\n")
    with pytest.raises(KneenavError, match="not a number"):
        read_points(f)
    f.write_text("1+2j,0,0\n")
    with pytest.raises(KneenavError, match="not a number"):
        read_points(f)


def test_slicer_point_files(tmp_path):
    import json

    P = np.array([[10.0, 20.0, 30.0], [-5.0, 6.5, 7.0]])
    ras = P * [-1, -1, 1]
    doc = {"markups": [{"type": "Fiducial", "coordinateSystem": "RAS", "coordinateUnits": "mm",
                        "controlPoints": [
                            {"label": f"F-{i}", "position": list(r), "positionStatus": "defined"}
                            for i, r in enumerate(ras)]
                        + [{"label": "skip", "position": [0, 0, 0],
                            "positionStatus": "undefined"}]}]}
    m = tmp_path / "pts.mrk.json"
    m.write_text(json.dumps(doc))
    np.testing.assert_allclose(read_points(m), P)
    doc["markups"][0]["coordinateSystem"] = "LPS"
    m.write_text(json.dumps(doc))
    np.testing.assert_allclose(read_points(m), ras)
    fcsv = tmp_path / "pts.fcsv"
    fcsv.write_text(
        "# Markups fiducial file version = 4.11\n# CoordinateSystem = RAS\n"
        "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n"
        + "".join(f"vtkMRMLMarkupsFiducialNode_{i},{r[0]},{r[1]},{r[2]},0,0,0,1,1,1,0,F-{i},,\n"
                  for i, r in enumerate(ras)))
    np.testing.assert_allclose(read_points(fcsv), P)
    fcsv.write_text(fcsv.read_text().replace("= RAS", "= LPS"))
    np.testing.assert_allclose(read_points(fcsv), ras)
    doc["markups"][0]["controlPoints"] = []
    m.write_text(json.dumps(doc))
    with pytest.raises(KneenavError, match="no points"):
        read_points(m)


@pytest.mark.parametrize("kind", ["obj", "off", "ascii ply", "stl", "ascii stl"])
def test_truncated_meshes_refused(femur_l_round_trips, tmp_path, kind):
    _raw, files = femur_l_round_trips
    data = files[kind].read_bytes()
    for frac in (0.5, 0.999):
        cut = tmp_path / f"cut_{frac}{files[kind].suffix}"
        cut.write_bytes(data[: int(len(data) * frac)])
        with pytest.raises(KneenavError, match="truncated|no triangles|could not read"):
            Surface.load(cut)
    if kind in ("off", "ascii ply"):  # cut at a line boundary: the header's counts tell
        text = data.decode()
        cut = tmp_path / f"lines{files[kind].suffix}"
        cut.write_text(text[: text.rindex("\n", 0, len(text) - 40) + 1])
        with pytest.raises(KneenavError, match="header promises"):
            Surface.load(cut)
