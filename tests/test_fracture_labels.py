"""Label-volume input: voxelized pieces -> closed surfaces with near-planar fracture faces,
leg length from voxel counts, and every user mistake a KneenavError."""

import numpy as np
import pytest
import trimesh

from kneenav.errors import KneenavError
from kneenav.fracture.frame import fracture_faces
from kneenav.fracture.labels import (
    SLAB_MM,
    label_pieces,
    slab_area_mm2,
    voxelize,
)
from kneenav.fracture.leg_length import leg_length_mm
from kneenav.surface import Surface
from kneenav.transforms import rotation_about_axis
from kneenav.volume import Volume

R_MM, GAP_MM = 10.0, 20.0


def _cyl(z0, z1):
    return trimesh.creation.cylinder(radius=R_MM, segment=[[0, 0, z0], [0, 0, z1]],
                                     sections=96)


@pytest.fixture(scope="module")
def tilted():
    """A shaft (cylinder) tilted off the voxel grid, cut into proximal, distal and the gap."""
    R = rotation_about_axis([1.0, 2.0, 0.5], 25.0, [0, 0, 0])
    pieces = [_cyl(GAP_MM / 2, GAP_MM / 2 + 35), _cyl(-GAP_MM / 2 - 35, -GAP_MM / 2),
              _cyl(-GAP_MM / 2, GAP_MM / 2)]
    for p in pieces:
        p.apply_transform(R)
    return R, pieces, voxelize(pieces, [1, 2, 3], 0.8)


def test_voxel_leg_length_of_a_cylinder(tilted):
    # comminution voxels / mean voxel-counted section area; both counts are unbiased
    # samples of the same solid, so the voxel size limits it only through counting noise:
    # measured 0.02-0.10 mm at 0.8 mm voxels over 3 tilts (20 mm slabs: <= 0.03 mm)
    R, pieces, vol = tilted
    to_frame = np.linalg.inv(R)
    a_p = slab_area_mm2(vol.array == 1, vol, to_frame, GAP_MM / 2, GAP_MM / 2 + SLAB_MM)
    a_d = slab_area_mm2(vol.array == 2, vol, to_frame, -GAP_MM / 2 - SLAB_MM, -GAP_MM / 2)
    exact = pieces[0].area_faces[np.abs(pieces[0].face_normals @ R[:3, 2]) > 0.99][:1]
    assert exact.size  # the cylinder's cap exists
    area = abs(pieces[2].volume) / GAP_MM  # the 96-gon's exact section area
    assert a_p == pytest.approx(area, rel=0.01) and a_d == pytest.approx(area, rel=0.01)
    v = np.count_nonzero(vol.array == 3) * 0.8**3
    assert leg_length_mm(v, [a_p, a_d]) == pytest.approx(GAP_MM, abs=0.1)
    assert v == pytest.approx(abs(pieces[2].volume), rel=0.005)


def test_near_planar_fracture_faces(tilted):
    R, pieces, vol = tilted
    lp = label_pieces(vol)
    assert lp.proximal.is_watertight and lp.distal.is_watertight
    assert lp.labels == {"proximal": 1, "distal": 2, "comminution": (3,)}
    intact = Surface.from_mesh(_cyl(-GAP_MM / 2 - 35, GAP_MM / 2 + 35).apply_transform(R),
                               check_units=False)
    m = lp.proximal
    # planar facets only: the staircase of a voxelized cut face is not found
    assert not fracture_faces(m, intact).any()
    mask = fracture_faces(m, intact, near_planar=True)
    # the cut face at the gap is found, with its plane's normal; the far end is the
    # intact bone's own end (on the reference surface, not through its interior): not taken
    axis = R[:3, 2]
    n = m.face_normals[mask]
    lower = (m.triangles_center[mask] @ axis) < GAP_MM / 2 + 17.5
    assert lower.all()
    n_low = np.average(n[lower], axis=0, weights=m.area_faces[mask][lower])
    assert np.degrees(np.arccos(-n_low @ axis / np.linalg.norm(n_low))) < 2.0
    cap = m.area_faces[mask][lower].sum()
    assert 0.7 * np.pi * R_MM**2 < cap < 1.05 * np.pi * R_MM**2
    # the bone surface (the cylinder's side) is not taken
    assert (np.abs(m.face_normals[mask] @ axis) > np.cos(np.radians(45))).all()


def test_label_values_and_errors(tilted):
    R, pieces, vol = tilted
    moved = vol.with_array(np.where(vol.array == 3, 7, vol.array).astype(np.uint8))
    assert label_pieces(moved, comminution=[7]).labels["comminution"] == (7,)
    assert label_pieces(moved, comminution=[]).comminution == ()
    with pytest.raises(KneenavError, match="proximal label 5 has no voxel"):
        label_pieces(vol, proximal=5)
    with pytest.raises(KneenavError, match="comminution label 9"):
        label_pieces(vol, comminution=[9])
    with pytest.raises(KneenavError, match="both"):
        label_pieces(vol, distal=1)
    with pytest.raises(KneenavError, match="positive integer"):
        label_pieces(vol, proximal=0)
    with pytest.raises(KneenavError, match="empty"):
        label_pieces(vol.with_array(np.zeros_like(vol.array)))
    with pytest.raises(KneenavError, match="non-integer"):
        label_pieces(vol.with_array(vol.array + 0.5))
    with pytest.raises(KneenavError, match="label Volume"):
        label_pieces(vol.array)
    speck = np.zeros((20, 20, 20), np.uint8)
    speck[5:15, 5:15, 5:15], speck[2, 2, 2] = 1, 2
    with pytest.raises(KneenavError, match="distal label gives no closed surface"):
        label_pieces(Volume(speck, (0.8, 0.8, 0.8)))
    with pytest.raises(KneenavError, match="one label value per mesh"):
        voxelize(pieces, [1, 2])
    with pytest.raises(KneenavError, match="voxel size"):
        voxelize(pieces, [1, 2, 3], 0.0)


def test_a_field_of_view_cut_through_the_widened_shaft_is_not_the_femoral_head():
    # regression (the label study's MC22 left, configuration 2, oracle: first "no fracture
    # surface found", then x 9 mm off with the proximal fit scaled 1.2): the proximal
    # fragment widens toward the trochanters but is cut by the field of view; the voxelized
    # cut is a staircase, no planar facet, so it was taken for the femoral head and the
    # fragment placed flush with the atlas's top with three free scales. Then (spread
    # surface samples) the same for the distal piece: its field-of-view cut through the
    # widened metaphysis taken for the condyles, every start 40-65 mm too low, rotation
    # 185 deg off (rejected, but the oracle must not fail)
    from conftest import femur_path

    from kneenav.anatomy.detection import detect_landmarks
    from kneenav.anatomy.mirror import mirror
    from kneenav.atlas import Atlas
    from kneenav.fracture.labels import label_malalignment
    from kneenav.fracture.malalignment import score
    from kneenav.fracture.simulate import simulate_fracture

    s = Surface.load(femur_path("MC22_femur_l.ply"))
    lm = detect_landmarks(s)
    rng = np.random.default_rng([0, 2, sum(map(ord, "MC22_femur_l"))])
    case = simulate_fracture(s, lm, rng, gap_mm=rng.uniform(50.0, 76.0),
                             oblique_deg=rng.uniform(0.0, 20.0), comminution_pieces=3,
                             fov_mm=305.0)
    vol = voxelize([case.proximal, case.distal, *case.comminution],
                   [1, 2, *range(3, 3 + len(case.comminution))], 0.8)
    r = label_malalignment(vol, "left", Atlas(*mirror(s, lm)[:2], "own mirrored")).result
    err = score(r.as_dict(), case.truth)["error"]
    np.testing.assert_allclose(r.scales, 1.0, atol=0.01)
    # meshes give 0.01 mm here; the voxelized surfaces 0.26 mm, 0.44 deg, 0.48 mm in z
    for k in ("x_mm", "y_mm", "flexion_extension_deg", "varus_valgus_deg", "rotation_deg"):
        assert abs(err[k]) < 0.5, (k, err)
    assert abs(err["z_mm"]) < 1.0 and abs(err["leg_length_mm"]) < 1.0
