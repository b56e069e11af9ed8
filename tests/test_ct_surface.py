"""Bone surface from CT: marching cubes on shapes of known area and volume, placement, errors."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from kneenav import KneenavError
from kneenav.ct import bone_surface, write_mesh
from kneenav.volume import Volume

INSIDE, OUTSIDE = 1500.0, 40.0


def _phantom(signed_distance, n, h):
    """A CT of one shape: partial-volume ramp from soft tissue to cortical bone (HU)."""
    g = (np.arange(n) - n / 2 + 0.3) * h
    Z, Y, X = np.meshgrid(g, g, g, indexing="ij")
    d = signed_distance(X, Y, Z)
    return (OUTSIDE + (INSIDE - OUTSIDE) * np.clip(0.5 - d / h, 0, 1)).astype(np.float32), g


HALF = 0.5 * (INSIDE + OUTSIDE)
DIRECTIONS = [np.eye(3), Rotation.from_euler("xyz", [20, 30, -40], degrees=True).as_matrix(),
              np.diag([-1.0, -1.0, 1.0]), np.diag([1.0, 1.0, -1.0])]


@pytest.mark.parametrize("D", DIRECTIONS, ids=["axes", "oblique", "rotated180", "mirrored"])
def test_sphere_area_volume_and_placement(D):
    R, h = 20.0, 1.0
    arr, g = _phantom(lambda X, Y, Z: np.sqrt(X**2 + Y**2 + Z**2) - R, 56, h)
    origin = np.array([-10.0, 25.0, 300.0])
    bs = bone_surface(Volume(arr, (h, h, h), origin, D), HALF)
    assert len(bs.components) == 1 and bs.mesh.is_watertight
    assert bs.area_mm2 == pytest.approx(4 * np.pi * R**2, rel=0.01)
    assert bs.volume_mm3 == pytest.approx(4 / 3 * np.pi * R**3, rel=0.01)
    # centred where the voxel geometry puts the sphere's centre
    centre_ijk = np.full(3, -g[0] / h)
    centre = origin + D @ (h * centre_ijk)
    np.testing.assert_allclose(bs.mesh.vertices.mean(axis=0), centre, atol=0.05)
    # outward normals
    out = bs.mesh.triangles_center - centre
    assert (np.einsum("ij,ij->i", out, bs.mesh.face_normals) > 0).all()


def test_box_area_and_volume():
    a, h = np.array([60.0, 50.0, 40.0]), 0.5
    arr, _ = _phantom(
        lambda X, Y, Z: np.max(np.abs(np.stack([X, Y, Z], -1)) - a[::-1] / 2, axis=-1), 140, h)
    bs = bone_surface(Volume(arr, (0.5, 0.5, 0.5)), HALF)
    assert bs.area_mm2 == pytest.approx(2 * (a[0] * a[1] + a[1] * a[2] + a[0] * a[2]), rel=0.01)
    assert bs.volume_mm3 == pytest.approx(a.prod(), rel=0.01)


def test_marrow_is_filled_and_specks_removed_and_components_ordered():
    h = 1.0
    g = np.arange(60) - 30.0 + 0.3
    Z, Y, X = np.meshgrid(g, g, g, indexing="ij")
    big = np.sqrt(X**2 + Y**2 + Z**2)
    arr = np.full(big.shape, OUTSIDE, np.float32)
    arr[(big < 20) & (big > 16)] = INSIDE  # cortical shell
    arr[(big <= 16)] = 20.0  # marrow (below threshold): filled, no inner surface
    small = np.sqrt((X - 24) ** 2 + (Y - 24) ** 2 + (Z - 24) ** 2)
    arr[small < 4] = INSIDE  # a second piece
    arr[30, 2, 2] = INSIDE  # a one-voxel speck
    bs = bone_surface(Volume(arr, (h, h, h)))
    assert len(bs.components) == 2 and bs.removed_specks == 1
    assert bs.components[0].volume_mm3 > bs.components[1].volume_mm3
    assert bs.components[0].volume_mm3 == pytest.approx(4 / 3 * np.pi * 20**3, rel=0.1)


def test_thresholds_combine_as_union():
    h = 1.0
    g = np.arange(40) - 20.0 + 0.3
    Z, Y, X = np.meshgrid(g, g, g, indexing="ij")
    arr = np.full(X.shape, OUTSIDE, np.float32)
    arr[(np.abs(X) < 10) & (np.abs(Y) < 10) & (np.abs(Z - 5) < 5)] = 1500.0  # cortical
    arr[(np.abs(X) < 10) & (np.abs(Y) < 10) & (np.abs(Z + 5) < 5)] = 350.0  # cancellous end
    only_cortex = bone_surface(Volume(arr, (h, h, h)), 1200).volume_mm3
    both = bone_surface(Volume(arr, (h, h, h)), (1200, 300)).volume_mm3
    only_low = bone_surface(Volume(arr, (h, h, h)), 300).volume_mm3
    assert both > 1.8 * only_cortex
    assert both == pytest.approx(only_low, rel=0.02)


def test_smoothing_keeps_the_surface():
    arr, _ = _phantom(lambda X, Y, Z: np.sqrt(X**2 + Y**2 + Z**2) - 15.0, 44, 1.0)
    bs = bone_surface(Volume(arr, (1.0, 1.0, 1.0)), HALF, smooth_sigma_mm=0.7)
    assert bs.volume_mm3 == pytest.approx(4 / 3 * np.pi * 15**3, rel=0.02)


def test_no_voxel_above_threshold():
    arr = np.full((5, 5, 5), 40.0, np.float32)
    with pytest.raises(KneenavError, match="no voxel reaches 300 HU"):
        bone_surface(Volume(arr, (1, 1, 1)))


def test_only_specks():
    arr = np.full((9, 9, 9), 40.0, np.float32)
    arr[4, 4, 4] = 1500
    with pytest.raises(KneenavError, match="only specks"):
        bone_surface(Volume(arr, (1, 1, 1)))


@pytest.mark.parametrize("bad", [dict(smooth_sigma_mm=0.0), dict(thresholds_hu=[np.nan])])
def test_bad_options(bad):
    arr = np.full((5, 5, 5), 1500.0, np.float32)
    with pytest.raises(KneenavError):
        bone_surface(Volume(arr, (1, 1, 1)), **bad)


@pytest.mark.parametrize("suffix", [".stl", ".ply"])
def test_export(tmp_path, suffix):
    arr, _ = _phantom(lambda X, Y, Z: np.sqrt(X**2 + Y**2 + Z**2) - 10.0, 30, 1.0)
    bs = bone_surface(Volume(arr, (1.0, 1.0, 1.0), (5.0, 6.0, 7.0)), HALF)
    p = write_mesh(bs.mesh, tmp_path / f"bone{suffix}")
    back = trimesh.load(p, process=False)
    np.testing.assert_allclose(back.bounds, bs.mesh.bounds, atol=1e-4)
    assert back.volume == pytest.approx(bs.volume_mm3, rel=1e-5)
    with pytest.raises(KneenavError, match="cannot write"):
        write_mesh(bs.mesh, tmp_path / "bone.obj")


def test_crop_to_bone_keeps_patient_coordinates():
    from kneenav.ct import crop_to_bone

    arr = np.full((30, 40, 50), 40.0, np.float32)
    arr[10:15, 20:25, 30:35] = 1500.0
    D = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    v = Volume(arr, (0.5, 0.7, 0.9), (1.0, 2.0, 3.0), D)
    c = crop_to_bone(v, 300, margin=2)
    assert c.array.shape == (9, 9, 9)
    # the same voxel lands at the same LPS point
    np.testing.assert_allclose(c.ijk_to_lps @ [2, 2, 2, 1], v.ijk_to_lps @ [30, 20, 10, 1])
    with pytest.raises(KneenavError, match="no voxel reaches"):
        crop_to_bone(v, 5000)
