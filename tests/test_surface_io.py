"""Surface validation, exact closest points, and file reading."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import trimesh
from conftest import femur_path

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
    s = Surface.load(femur_dir / "MC22_femur_l.ply")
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
