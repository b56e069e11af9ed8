"""python-fcl interpenetration check on constructed cases."""

import pytest
import trimesh

from kneenav.fracture.collision import contact, overlaps


def _box(x):
    # finely triangulated: the depth is measured at vertices (as on bone meshes)
    b = trimesh.creation.box(extents=(10, 10, 10))
    for _ in range(4):
        b = b.subdivide()
    b.apply_translation([x, 0, 0])
    return b


def test_constructed_interpenetration_detected():
    a, b = _box(0), _box(7)
    assert overlaps(a, b)
    c = contact(a, b)
    assert c.overlap and c.depth_mm == pytest.approx(3.0, abs=1e-6) and c.gap_mm == 0


def test_gap_measured():
    c = contact(_box(0), _box(14.5))
    assert not c.overlap and c.depth_mm == 0 and c.gap_mm == pytest.approx(4.5, abs=1e-6)


def test_contained_piece_is_an_overlap():
    small = trimesh.creation.box(extents=(2, 2, 2))
    assert not overlaps(_box(0), small)  # no crossing surfaces ...
    c = contact(_box(0), small)
    assert c.overlap and c.depth_mm == pytest.approx(4.0, abs=1e-6)  # ... but inside
