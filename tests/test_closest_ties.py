"""Ties (closest point on a shared edge or corner) in the compiled engine: libigl's triangle
near the bone, the compiled one far from it, distances exact either way."""

from __future__ import annotations

import time

import igl
import numpy as np
import pytest

pytest.importorskip("numba", reason="the compiled engine needs numba (pip install kneenav[fast])")
from kneenav.closest import TIE_PARITY_MM, TriangleTree  # noqa: E402


def test_far_stray_points_are_exact_and_skip_libigl(atlas_surface):
    V, F = np.asarray(atlas_surface.vertices, float), np.asarray(atlas_surface.faces, np.int64)
    tree = TriangleTree(V, F)
    rng = np.random.default_rng(0)
    centre = V.mean(axis=0)
    far = centre + rng.uniform(-300, 300, (600, 3))
    near = V[rng.choice(len(V), 200, replace=False)] + rng.normal(0, 0.5, (200, 3))
    on_vertex = V[rng.choice(len(V), 50, replace=False)]  # ties at a corner, 0 mm away
    P = np.vstack([far, near, on_vertex])
    t0 = time.perf_counter()
    sq, tri, C = tree.query(P)
    assert time.perf_counter() - t0 < 30  # not a timing target: catches a runaway fallback
    aabb = igl.AABB()
    aabb.init(V, F)
    ref_sq, ref_tri, _ = aabb.squared_distance(V, F, P)  # the tree break_ties asks
    assert np.allclose(np.sqrt(sq), np.sqrt(np.asarray(ref_sq).reshape(-1)), atol=1e-9)
    # the reported point lies on the reported triangle at the reported distance
    on_tri, _, _ = igl.point_mesh_squared_distance(C, V, F[tri])
    assert np.max(on_tri) < 1e-12
    assert np.allclose(np.sum((P - C) ** 2, axis=1), sq, atol=1e-9)
    # within TIE_PARITY_MM the tie goes to libigl's triangle (ICP's normals unchanged)
    near_ties = np.sqrt(sq) <= TIE_PARITY_MM
    assert np.array_equal(tri[near_ties][-50:], np.asarray(ref_tri).reshape(-1)[near_ties][-50:])
    # far away: nearly every stray point ties at a vertex; they are not sent to libigl
    stray = far[np.sqrt(sq[: len(far)]) > 2 * TIE_PARITY_MM]
    assert len(stray) > 500
    assert tree.break_ties(stray, *[a.copy() for a in tree.query(stray)]) == 0
    assert tree.break_ties(on_vertex, *[a.copy() for a in tree.query(on_vertex)]) == 50
