"""Leg length from comminution volume / bordering section area; cylinder with a known gap."""

import numpy as np
import pytest
import trimesh

from kneenav.errors import KneenavError
from kneenav.fracture.frame import section_area, section_centroid
from kneenav.fracture.leg_length import leg_length_mm, mesh_volume_mm3, voxel_volume_mm3
from kneenav.fracture.simulate import cut


@pytest.mark.parametrize("tilt_deg", [0.0, 25.0])
def test_cylinder_with_known_gap(tilt_deg):
    cyl = trimesh.creation.cylinder(radius=12.0, height=300.0, sections=256)
    gap = 33.0
    t = np.radians(tilt_deg)
    n = np.array([np.sin(t), 0.0, np.cos(t)])
    up, lo = np.array([0, 0, gap / 2]), np.array([0, 0, -gap / 2])
    prox, dist = cut(cyl, up, n), cut(cyl, lo, -n)
    comm = cut(cut(cyl, lo, n), up, -n)
    # full sections beyond the oblique cut faces
    reach = 12.0 * np.tan(t) + 0.5
    a_p = section_area(prox, up + [0, 0, reach], [0, 0, 1])
    a_d = section_area(dist, lo - [0, 0, reach], [0, 0, 1])
    L = leg_length_mm(mesh_volume_mm3(comm), [a_p, a_d])
    assert L == pytest.approx(gap, abs=0.1)
    # split comminution: the same total volume
    pieces = [cut(comm, [0, 0, 0], [1, 1, 0]), cut(comm, [0, 0, 0], [-1, -1, 0])]
    assert leg_length_mm(mesh_volume_mm3(pieces), [a_p, a_d]) == pytest.approx(gap, abs=0.1)
    np.testing.assert_allclose(section_centroid(prox, up + [0, 0, reach], [0, 0, 1]),
                               up + [0, 0, reach], atol=1e-6)


def test_voxels():
    lab = np.zeros((10, 10, 10), int)
    lab[2:5, 2:6, 1:3] = 3
    assert voxel_volume_mm3(lab, 3, (0.5, 0.5, 2.0)) == pytest.approx(24 * 0.5)
    with pytest.raises(KneenavError, match="spacing"):
        voxel_volume_mm3(lab, 3, (0.5, 0, 1))


def test_errors():
    with pytest.raises(KneenavError, match="cross-section"):
        leg_length_mm(100.0, [0.0, 10.0])
    with pytest.raises(KneenavError, match="cross-section"):
        leg_length_mm(100.0, [])
    with pytest.raises(KneenavError, match="volume"):
        leg_length_mm(-1.0, [10.0])
    open_mesh = trimesh.creation.box()
    open_mesh.update_faces(np.arange(len(open_mesh.faces) - 1))
    with pytest.raises(KneenavError, match="closed"):
        mesh_volume_mm3(open_mesh)
    with pytest.raises(KneenavError, match="misses"):
        section_centroid(trimesh.creation.box(), [0, 0, 5], [0, 0, 1])
    assert section_area(trimesh.creation.box(), [0, 0, 5], [0, 0, 1]) == 0.0
    with pytest.raises(KneenavError, match="no closed piece"):
        cut(trimesh.creation.box(), [0, 0, 5], [0, 0, 1])
