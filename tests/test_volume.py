"""CT volume reading and writing: geometry (spacing, origin, direction) survives every format."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kneenav import KneenavError
from kneenav.volume import Volume, read_volume, write_dicom_series, write_volume


@pytest.fixture()
def oblique_volume() -> Volume:
    rng = np.random.default_rng(3)
    arr = rng.integers(-1000, 2000, size=(5, 7, 9)).astype(np.int16)
    D = Rotation.from_euler("xyz", [10, -20, 35], degrees=True).as_matrix()
    return Volume(arr, (0.8, 0.9, 1.25), (-120.5, 33.0, 410.25), D)


def _same(a: Volume, b: Volume, atol=1e-5):
    np.testing.assert_array_equal(a.array, b.array)
    np.testing.assert_allclose(a.spacing, b.spacing, atol=atol)
    np.testing.assert_allclose(a.origin, b.origin, atol=atol)
    np.testing.assert_allclose(a.direction, b.direction, atol=atol)
    np.testing.assert_allclose(a.ijk_to_lps, b.ijk_to_lps, atol=atol)


def test_ijk_to_lps_matches_simpleitk(oblique_volume):
    import SimpleITK as sitk

    v = oblique_volume
    img = sitk.GetImageFromArray(v.array)
    img.SetSpacing(v.spacing)
    img.SetOrigin(v.origin)
    img.SetDirection(tuple(v.direction.ravel()))
    for ijk in [(0, 0, 0), (8, 0, 0), (0, 6, 0), (3, 2, 4)]:
        expected = img.TransformIndexToPhysicalPoint(ijk)
        got = v.ijk_to_lps @ np.array([*ijk, 1.0])
        np.testing.assert_allclose(got[:3], expected, atol=1e-9)
    np.testing.assert_allclose(v.lps_to_ijk @ v.ijk_to_lps, np.eye(4), atol=1e-12)
    assert v.shape_xyz == (9, 7, 5)
    # array[k, j, i] is voxel (i, j, k)
    assert img.GetPixel(3, 2, 4) == v.array[4, 2, 3]


@pytest.mark.parametrize("suffix", [".nii", ".nii.gz", ".nrrd", ".mha"])
def test_round_trip_keeps_values_and_geometry(tmp_path, oblique_volume, suffix):
    p = write_volume(oblique_volume, tmp_path / f"ct{suffix}")
    _same(read_volume(p), oblique_volume)


def test_dicom_series_round_trip(tmp_path, oblique_volume):
    files = write_dicom_series(oblique_volume, tmp_path / "series")
    assert len(files) == oblique_volume.array.shape[0]
    back = read_volume(tmp_path / "series")
    np.testing.assert_allclose(back.array, oblique_volume.array, atol=0.5)
    np.testing.assert_allclose(back.spacing, oblique_volume.spacing, atol=1e-4)
    np.testing.assert_allclose(back.origin, oblique_volume.origin, atol=1e-4)
    np.testing.assert_allclose(back.direction, oblique_volume.direction, atol=1e-5)


def test_missing_file(tmp_path):
    with pytest.raises(KneenavError, match="not found"):
        read_volume(tmp_path / "nope.nii.gz")


def test_not_an_image(tmp_path):
    p = tmp_path / "notes.nii"
    p.write_text("this is not a scan")
    with pytest.raises(KneenavError, match="could not read"):
        read_volume(p)


def test_folder_without_dicom(tmp_path):
    with pytest.raises(KneenavError, match="without a DICOM series"):
        read_volume(tmp_path)


def test_two_d_image_is_refused(tmp_path):
    import SimpleITK as sitk

    p = tmp_path / "xray.nrrd"
    sitk.WriteImage(sitk.GetImageFromArray(np.zeros((8, 8), np.int16)), str(p))
    with pytest.raises(KneenavError, match="2-D image"):
        read_volume(p)
    p1 = tmp_path / "slice.nrrd"
    sitk.WriteImage(sitk.GetImageFromArray(np.zeros((1, 8, 8), np.int16)), str(p1))
    with pytest.raises(KneenavError, match="single slice"):
        read_volume(p1)


def test_colour_image_is_refused(tmp_path):
    import SimpleITK as sitk

    p = tmp_path / "rgb.mha"
    sitk.WriteImage(sitk.GetImageFromArray(np.zeros((3, 8, 8, 3), np.uint8), isVector=True),
                    str(p))
    with pytest.raises(KneenavError, match="values per voxel"):
        read_volume(p)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(array=np.zeros((4, 4)), spacing=(1, 1, 1)), "3-D"),
        (dict(array=np.zeros((2, 2, 2)), spacing=(1, 0, 1)), "positive"),
        (dict(array=np.zeros((2, 2, 2)), spacing=(1, 1, 1), origin=(0, np.nan, 0)), "origin"),
        (dict(array=np.zeros((2, 2, 2)), spacing=(1, 1, 1), direction=np.ones((3, 3))),
         "orthonormal"),
    ],
)
def test_bad_geometry(kwargs, match):
    with pytest.raises(KneenavError, match=match):
        Volume(**kwargs)


def test_write_refuses_unknown_format(tmp_path, oblique_volume):
    with pytest.raises(KneenavError, match="cannot write"):
        write_volume(oblique_volume, tmp_path / "ct.png")


def test_dicom_leaves_the_locale_alone(tmp_path, oblique_volume):
    """Regression: GDCM reset the C locale, after which subprocess output decoded as ASCII."""
    import locale

    before = locale.setlocale(locale.LC_CTYPE)
    write_dicom_series(oblique_volume, tmp_path / "s")
    read_volume(tmp_path / "s")
    assert locale.setlocale(locale.LC_CTYPE) == before
