"""The candidate-triangle grid (kneenav.closest_grid): the tree's exact answers, bit for
bit, on random and adversarial points (far, outside the grid, beyond the band, on edges and
vertices, on cell faces), through table growth and a full grid, and in ICP."""

from __future__ import annotations

import igl
import numpy as np
import pytest
import trimesh

pytest.importorskip("numba", reason="the compiled engine needs numba (pip install kneenav[fast])")
from kneenav import closest  # noqa: E402
from kneenav.closest import TriangleTree  # noqa: E402
from kneenav.closest_grid import CandidateGrid, GridTracker  # noqa: E402


@pytest.fixture(scope="module")
def tree(atlas_surface):
    return TriangleTree(np.asarray(atlas_surface.vertices, float),
                        np.asarray(atlas_surface.faces, np.int64))


def _grid_query(grid, P, prev=None):
    n = len(P)
    out = np.empty(n), np.empty(n, np.int64), np.empty((n, 3))
    grid.query(np.ascontiguousarray(P, dtype=float),
               np.full(n, -1, np.int64) if prev is None else prev, *out)
    return out


def _adversarial(V, F, rng, n, spread):
    """Points near the surface plus vertices, edge midpoints, their normal offsets and far
    points, some outside the grid's box."""
    tri = V[F]
    pick = rng.choice(len(F), n)
    w = rng.dirichlet([1, 1, 1], n)
    on_face = np.einsum("ij,ijk->ik", w, tri[pick])
    centre = V.mean(axis=0)
    return np.vstack([
        on_face + rng.normal(0, spread, (n, 3)),
        V[rng.choice(len(V), n // 4)],  # ties at a corner, 0 mm away
        0.5 * (tri[pick[: n // 4], 0] + tri[pick[: n // 4], 1]),  # on an edge
        V[rng.choice(len(V), n // 4)] + rng.normal(0, 2.0, (n // 4, 3)),
        centre + rng.uniform(-3, 3, (n // 4, 3)) * np.ptp(V, axis=0),  # far / outside
    ])


def _assert_same_as_tree(tree, grid, P):
    sq0, tri0, C0 = tree.query(P, ties=False)
    sq, tri, C = _grid_query(grid, P)
    assert np.array_equal(tri, tri0)
    assert np.array_equal(sq, sq0)
    assert np.array_equal(C, C0)
    return sq, tri, C


def test_small_mesh_matches_tree_and_brute_force():
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=20.0)
    V, F = np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)
    tree = TriangleTree(V, F)
    rng = np.random.default_rng(3)
    P = _adversarial(V, F, rng, 400, 1.0)
    # cell-face points: exactly on the grid lines of a 0.5 mm grid
    grid = CandidateGrid(tree, cell_mm=0.5, band_mm=3.0, pad_mm=2.0, build_after=0)
    g0 = grid.geo[:3]
    P = np.vstack([P, g0 + 0.5 * np.round((P[:100] - g0) / 0.5)])
    sq, tri, C = _assert_same_as_tree(tree, grid, P)
    # brute force: the nearest of every triangle, one at a time (libigl's point-triangle)
    brute = np.min([igl.point_mesh_squared_distance(P, V, F[[t]])[0] for t in range(len(F))],
                   axis=0)
    assert np.max(np.abs(np.sqrt(sq) - np.sqrt(brute))) < 1e-9
    assert grid.n_cells > 0 and grid.st[3] > 0  # some listed, some answered by the tree


def test_atlas_random_points_match_libigl_through_growth(atlas_surface, tree):
    V, F = tree.V, tree.F
    grid = CandidateGrid(tree, cell_mm=1.0, band_mm=6.0, build_after=0)
    # start from tiny tables: every growth path (keys, cells, list entries) runs
    grid.keys, grid.vals = np.full(4, -1, np.int64), np.zeros(4, np.int64)
    grid.cell_start, grid.cell_cnt = np.zeros(2, np.int64), np.zeros(2, np.int32)
    grid.pool_k, grid.pool_d = np.zeros(8, np.int32), np.zeros(8, np.float32)
    rng = np.random.default_rng(7)
    P = _adversarial(V, F, rng, 2000, 0.5)
    sq, _, _ = _assert_same_as_tree(tree, grid, P)
    aabb = igl.AABB()
    aabb.init(V, F)
    ref = np.asarray(aabb.squared_distance(V, F, P)[0]).reshape(-1)
    assert np.max(np.abs(np.sqrt(sq) - np.sqrt(ref))) < 1e-9
    assert grid.n_cells > 100
    # the second pass answers from the cells already built, the same way
    _assert_same_as_tree(tree, grid, P + 1e-7)


def test_full_grid_answers_from_the_tree(atlas_surface, tree, monkeypatch):
    monkeypatch.setattr("kneenav.closest_grid.MAX_ENTRIES", 64)
    grid = CandidateGrid(tree, cell_mm=1.0, build_after=0)
    grid.pool_k, grid.pool_d = np.zeros(64, np.int32), np.zeros(64, np.float32)
    rng = np.random.default_rng(11)
    P = atlas_surface.vertices[rng.choice(len(atlas_surface.vertices), 300)]
    _assert_same_as_tree(tree, grid, P + rng.normal(0, 0.3, P.shape))
    assert grid.st[4] == 1 and grid.st[1] <= 64  # full: no more cells, exact answers still
    monkeypatch.setattr("kneenav.closest_grid.MAX_SLOTS", 16)  # the hash table full
    grid = CandidateGrid(tree, cell_mm=1.0)
    grid.keys, grid.vals = np.full(16, -1, np.int64), np.zeros(16, np.int64)
    _assert_same_as_tree(tree, grid, P)
    _assert_same_as_tree(tree, grid, P)
    assert grid.st[4] == 1 and grid.st[2] <= 8 and len(grid.keys) == 16


def test_icp_with_the_grid_is_bit_identical(atlas_surface, distal_points, monkeypatch):
    import kneenav
    from kneenav import transforms as tf

    rng = np.random.default_rng(5)
    P = distal_points[:300]
    T_true = tf.rotation_about_axis(np.array([0.3, 0.5, 0.8]), 8.0, P.mean(axis=0))
    data = tf.apply(tf.invert(T_true), P) + rng.normal(0, 0.3, P.shape)
    out = {}
    for kind in ("list", "grid"):
        monkeypatch.setattr(closest, "TRACKER_KIND", kind)
        S = kneenav.Surface(atlas_surface.vertices, atlas_surface.faces)  # fresh trackers
        out[kind] = kneenav.register(data, S, np.eye(4))
        assert type(S.tracker(len(data))).__name__ == ("GridTracker" if kind == "grid"
                                                       else "Tracker")
    assert np.array_equal(out["grid"].transform, out["list"].transform)
    assert out["grid"].rms_history == out["list"].rms_history
    for kind, name in (("list", "Tracker"), ("grid", "GridTracker"), ("list", "Tracker")):
        monkeypatch.setattr(closest, "TRACKER_KIND", kind)  # one Surface, the kind changed
        assert type(S.tracker(len(data))).__name__ == name


def test_cells_are_built_on_their_second_visit(tree):
    grid = CandidateGrid(tree)  # the default: a cell visited once is answered by the tree
    rng = np.random.default_rng(13)
    P = tree.V[rng.choice(len(tree.V), 500)] + rng.normal(0, 0.4, (500, 3))
    _assert_same_as_tree(tree, grid, P)
    assert grid.n_cells == 0 and grid.st[2] > 0
    _assert_same_as_tree(tree, grid, P + 1e-6)  # the same cells again: built now
    assert grid.n_cells > 0
    _assert_same_as_tree(tree, grid, P - 1e-6)


def test_tracker_refuses_wrong_shape(tree):
    t = GridTracker(tree, 5)
    with pytest.raises(ValueError, match="follows 5 points"):
        t.query(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="grid' or 'list"):
        tree.tracker(5, "octree")
