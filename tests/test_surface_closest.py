"""The compiled closest-point tree and its warm-started tracker: exact against libigl."""

from __future__ import annotations

import igl
import numpy as np
import pytest
from conftest import femur_path

from kneenav import Surface

pytest.importorskip("numba", reason="the compiled engine needs numba (pip install kneenav[fast])")
from kneenav.closest import TriangleTree  # noqa: E402


@pytest.fixture(autouse=True)
def _numba_engine(monkeypatch):
    monkeypatch.setenv("KNEENAV_CLOSEST", "numba")  # these tests are about that engine


@pytest.fixture()
def numba_atlas(atlas_surface):
    """The shared atlas, on the compiled engine (a fresh Surface if the shared one is not)."""
    if atlas_surface.engine == "numba":
        return atlas_surface
    return Surface(atlas_surface.vertices, atlas_surface.faces, name=atlas_surface.name)


def igl_closest(V, F, P):
    sq, tri, C = igl.point_mesh_squared_distance(np.ascontiguousarray(P, dtype=float),
                                                 np.ascontiguousarray(V, dtype=float),
                                                 np.ascontiguousarray(F, dtype=np.int64))
    return np.asarray(sq), np.asarray(tri), np.asarray(C)


def assert_exact(out, V, F, P, tol=1e-9):
    """Same distance as libigl (1e-9 mm), and the reported point lies on the reported
    triangle at that distance."""
    sq, tri, C = out
    ref_sq, _, _ = igl_closest(V, F, P)
    np.testing.assert_allclose(np.sqrt(sq), np.sqrt(ref_sq), rtol=0, atol=tol)
    np.testing.assert_allclose(np.linalg.norm(C - P, axis=1), np.sqrt(sq), rtol=0, atol=tol)
    # the point is on its triangle: its distance to that triangle alone is zero
    for i in np.random.default_rng(0).choice(len(P), size=min(len(P), 25), replace=False):
        d, _, _ = igl_closest(V, F[tri[i]][None], C[i][None])
        assert d[0] < 1e-18, (i, d)


def near_and_far(S: Surface, rng, n: int) -> np.ndarray:
    V = S.vertices[rng.choice(len(S.vertices), n)]
    scale = rng.choice([0.05, 0.5, 3.0, 20.0, 200.0], size=(n, 1))
    return V + rng.normal(size=(n, 3)) * scale


@pytest.mark.parametrize("name", ["LHDL_CT_femur_r.ply", "MC22_femur_r.ply"])
def test_exact_on_real_femurs(name):
    S = Surface.load(femur_path(name))
    rng = np.random.default_rng(7)
    P = near_and_far(S, rng, 3000)
    assert_exact(S.closest_raw(P), S.vertices, S.faces, P)
    cp = S.closest(P)
    np.testing.assert_allclose(cp.normals, S.face_normals[cp.triangles])


def test_random_points_and_any_warm_triangle(numba_atlas):
    S = numba_atlas
    rng = np.random.default_rng(3)
    P = np.vstack([near_and_far(S, rng, 1000), rng.uniform(-400, 400, size=(500, 3))])
    # a warm triangle only bounds the search: a wrong one (random, far away) changes nothing
    for warm in (None, rng.integers(0, len(S.faces), len(P)), np.full(len(P), -1)):
        assert_exact(S.tree.query(P, warm), S.vertices, S.faces, P)
    with pytest.raises(ValueError):
        S.tree.query(P, np.full(len(P), len(S.faces)))


def test_tracker_exact_when_points_move_beyond_their_lists(numba_atlas):
    """Small steps (lists certify answers), then jumps larger than any list's reach,
    back-and-forth moves (an ICP trial pose that is rejected) and a far excursion."""
    S = numba_atlas
    rng = np.random.default_rng(11)
    P0 = S.sample(800, rng) + rng.normal(scale=0.3, size=(800, 3))
    track = S.tracker(len(P0))
    P = P0.copy()
    steps = [0.0, 0.05, 0.05, 0.01, 5.0, 0.001, 30.0, -30.0, 0.2, 0.2, 2.0, 0.0]
    for s in steps:
        P = P + s * rng.normal(size=P.shape) / np.sqrt(3)
        assert_exact(track.query(P), S.vertices, S.faces, P)
    assert track.fallbacks < track.queries  # the lists did answer some queries
    # every point moved by a rigid motion, the usual ICP case
    from kneenav.transforms import apply, rotation_about_axis

    for ang in (0.5, 0.5, 10.0, -10.0, 0.01):
        P = apply(rotation_about_axis(np.array([0.0, 0.6, 0.8]), ang, P.mean(axis=0)), P)
        assert_exact(track.query(P), S.vertices, S.faces, P)
    with pytest.raises(ValueError, match="follows 800 points"):
        track.query(P[:10])


def test_degenerate_triangles_answer_as_their_edges():
    """Zero-area triangles (a repeated vertex, three collinear vertices) are segments: the
    kernel (used without Surface's cleaning) gives the segment's closest point."""
    rng = np.random.default_rng(5)
    V = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [5, 5, 5], [20, 0, 0], [30, 0, 0],
                  [40, 0, 0], [0, 0, 20], [0, 0, 30]], dtype=float)
    F = np.array([[0, 1, 2],  # a proper triangle
                  [1, 3, 3],  # repeated vertex: segment 1-3
                  [4, 5, 6],  # collinear: segment 4-6
                  [7, 7, 7],  # a point
                  [8, 7, 8]])  # segment 7-8
    tree = TriangleTree(V, F, leaf_size=1)
    P = rng.uniform(-10, 45, size=(2000, 3))
    sq, tri, C = tree.query(P)

    def seg(a, b):
        ab = b - a
        t = np.clip(((P - a) @ ab) / max(ab @ ab, 1e-300), 0, 1)
        return np.sum((P - (a + t[:, None] * ab)) ** 2, axis=1)

    ref_tri, _, _ = igl_closest(V, F[:1], P)
    ref = np.min([ref_tri, seg(V[1], V[3]), seg(V[4], V[6]), seg(V[7], V[7]),
                  seg(V[7], V[8])], axis=0)
    np.testing.assert_allclose(np.sqrt(sq), np.sqrt(ref), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.sum((C - P) ** 2, axis=1), sq, rtol=1e-9, atol=1e-12)


def test_surface_closest_refuses_bad_points(numba_atlas):
    from kneenav.errors import KneenavError

    with pytest.raises(KneenavError):
        numba_atlas.closest(np.array([[np.nan, 0.0, 0.0]]))


def test_registration_independent_of_tracker_history(numba_atlas, distal_points):
    """The Surface hands the last tracker of a size out again (warm start); a registration
    must not depend on what it followed before: same result as on a fresh Surface."""
    from kneenav.registration import register
    from kneenav.transforms import apply, rotation_about_axis

    P = distal_points
    c = P.mean(axis=0)
    T_true = rotation_about_axis(np.array([0.3, 0.2, 0.93]), 6.0, c)
    data = apply(np.linalg.inv(T_true), P)
    other = apply(rotation_about_axis(np.array([1.0, 0.0, 0.0]), 40.0, c), P)
    numba_atlas.tracker(len(P)).query(other)  # leave the pooled tracker elsewhere
    a = register(data, numba_atlas, np.eye(4), model="rigid")
    fresh = Surface(numba_atlas.vertices, numba_atlas.faces)
    b = register(data, fresh, np.eye(4), model="rigid")
    np.testing.assert_array_equal(a.transform, b.transform)
    assert a.rms_history == b.rms_history
    assert np.all(np.diff(a.rms_history) <= 0)


def test_kernel_ties_and_distances_change_no_distance(numba_atlas):
    """Issue 12: ``kernel_ties`` keeps the kernel's triangle on a shared edge/corner instead of
    libigl's (same distances and points), only inside its block; ``distances`` is exact."""
    S = numba_atlas
    rng = np.random.default_rng(2)
    P = S.vertices[rng.choice(len(S.vertices), 400)] + rng.normal(size=(400, 3))  # many ties
    sq, tri, C = S.tracker(len(P)).query(P)
    with S.kernel_ties():
        t = S.tracker(len(P))
        assert not t.libigl_ties
        sq_k, tri_k, C_k = t.query(P)
    assert S.tracker(len(P)).libigl_ties  # restored after the block
    np.testing.assert_allclose(sq_k, sq, rtol=0, atol=1e-12)
    np.testing.assert_allclose(C_k, C, rtol=0, atol=1e-9)
    assert (tri_k != tri).any()  # vertex ties: the kernel's choice is not libigl's
    np.testing.assert_allclose(S.distances(P), np.sqrt(sq), rtol=0, atol=1e-12)
    assert_exact((S.distances(P) ** 2, tri, C), S.vertices, S.faces, P)
