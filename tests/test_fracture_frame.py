"""Fracture faces at the end of a fragment that must carry one (``end_fracture_faces``)."""

import numpy as np
import pytest
import trimesh

from kneenav.errors import KneenavError
from kneenav.fracture.frame import (
    DEEP_MM,
    SHALLOW_MM,
    end_fracture_faces,
    fracture_faces,
    full_section_level,
)
from kneenav.surface import Surface


def _cyl(radius, z0, z1):
    return trimesh.creation.cylinder(radius=radius, segment=[[0, 0, z0], [0, 0, z1]],
                                     sections=96)


def test_a_patient_shaft_wider_than_the_atlas_keeps_its_fracture_surface():
    # regression (fracture study S05/c0 with the MC22 right atlas: "no fracture surface
    # found at the proximal end"): a distal fragment whose shaft (r 14 mm) is wider than
    # the scaled atlas's (r 12 mm) has its cut face only 12 - 2/3 * 14 = 2.7 mm inside the
    # atlas on average, under DEEP_MM; its far end is cut by the field of view too
    piece = _cyl(14.0, -80.0, 0.0)
    atlas = Surface.from_mesh(_cyl(12.0, -150.0, 150.0), check_units=False)
    cap = np.abs(piece.face_normals[:, 2]) > 0.99
    upper = cap & (piece.triangles_center[:, 2] > -40.0)
    w = piece.area_faces[upper]
    depth = np.average(-atlas.signed_distance(piece.triangles_center[upper]), weights=w)
    assert SHALLOW_MM < depth < DEEP_MM
    assert not fracture_faces(piece, atlas).any()
    with pytest.raises(KneenavError, match="no fracture surface found at the proximal end"):
        full_section_level(piece.vertices[:, 2], piece.faces, fracture_faces(piece, atlas),
                           "proximal")
    mask = end_fracture_faces(piece, atlas, "proximal")
    # the upper cap, and nothing else (the lower cap, at the other end, is not taken)
    assert (mask == upper).all()
    assert full_section_level(piece.vertices[:, 2], piece.faces, mask,
                              "proximal") == pytest.approx(0.0)


def test_the_relaxed_rule_keeps_to_its_end_and_to_faces_across_the_shaft():
    # a piece of the atlas's own width: the strict rule finds both caps, nothing changes
    atlas = Surface.from_mesh(_cyl(12.0, -150.0, 150.0), check_units=False)
    same = _cyl(12.0, -80.0, 0.0)
    both = fracture_faces(same, atlas)
    assert (end_fracture_faces(same, atlas, "proximal") == both).all()
    # a piece lying outside the atlas: no cap is 1 mm inside, none is invented
    outside = _cyl(14.0, 200.0, 280.0)
    assert not end_fracture_faces(outside, atlas, "proximal").any()
    with pytest.raises(KneenavError, match="end must be"):
        end_fracture_faces(same, atlas, "top")
