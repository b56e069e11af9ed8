"""CT volumes: read and write scans with their geometry in patient coordinates (LPS, mm).

A :class:`Volume` is the voxel array as SimpleITK gives it (``array[k, j, i]``: slice, row,
column) together with the geometry that places voxel index ``(i, j, k)`` in the patient:
``LPS = origin + direction @ (spacing * (i, j, k))``. Readers and writers go through SimpleITK
so that NIfTI's RAS storage, NRRD space fields and DICOM orientation tags all arrive as LPS.
"""

from __future__ import annotations

import contextlib
import locale
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import KneenavError

__all__ = ["Volume", "read_volume", "write_volume", "write_dicom_series", "VOLUME_SUFFIXES"]

#: file endings read_volume accepts (a folder is read as a DICOM series)
VOLUME_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".nhdr", ".mha", ".mhd")
#: endings write_volume writes
WRITE_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".mha")


@dataclass(frozen=True, eq=False)
class Volume:
    """A 3-D scan: ``array`` (z, y, x) plus spacing (x, y, z mm), origin (LPS mm), direction."""

    array: np.ndarray
    spacing: tuple[float, float, float]
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    direction: np.ndarray = None  # type: ignore[assignment]  # 3 x 3, columns = i, j, k axes

    def __post_init__(self) -> None:
        a = np.asarray(self.array)
        if a.ndim != 3:
            raise KneenavError(
                f"a CT volume must be 3-D (slices x rows x columns); got array shape {a.shape}"
            )
        if min(a.shape) < 1:
            raise KneenavError(f"the volume is empty (shape {a.shape})")
        sp = np.asarray(self.spacing, dtype=float).reshape(-1)
        if sp.size != 3 or not np.isfinite(sp).all() or (sp <= 0).any():
            raise KneenavError(f"voxel spacing must be 3 positive sizes in mm; got {self.spacing}")
        org = np.asarray(self.origin, dtype=float).reshape(-1)
        if org.size != 3 or not np.isfinite(org).all():
            raise KneenavError(f"volume origin must be 3 finite LPS coordinates; got {self.origin}")
        D = np.eye(3) if self.direction is None else np.asarray(self.direction, dtype=float)
        if D.shape != (3, 3) or not np.isfinite(D).all():
            raise KneenavError(f"volume direction must be a 3 x 3 matrix; got shape {D.shape}")
        if not np.allclose(D.T @ D, np.eye(3), atol=1e-4):
            raise KneenavError("volume direction must be orthonormal (a rotation, maybe mirrored)")
        object.__setattr__(self, "array", a)
        object.__setattr__(self, "spacing", tuple(float(x) for x in sp))
        object.__setattr__(self, "origin", tuple(float(x) for x in org))
        object.__setattr__(self, "direction", D)

    @property
    def shape_xyz(self) -> tuple[int, int, int]:
        """Voxel counts along i, j, k (columns, rows, slices)."""
        return tuple(int(n) for n in self.array.shape[::-1])  # type: ignore[return-value]

    @property
    def ijk_to_lps(self) -> np.ndarray:
        """4 x 4 taking voxel index (i, j, k, 1) (x, y, z index) to patient LPS (mm)."""
        T = np.eye(4)
        T[:3, :3] = self.direction @ np.diag(self.spacing)
        T[:3, 3] = self.origin
        return T

    @property
    def lps_to_ijk(self) -> np.ndarray:
        """4 x 4 taking patient LPS (mm) to continuous voxel index (i, j, k)."""
        return np.linalg.inv(self.ijk_to_lps)

    def with_array(self, array: np.ndarray) -> Volume:
        """The same geometry holding another array of the same shape (e.g. a label map)."""
        a = np.asarray(array)
        if a.shape != self.array.shape:
            raise KneenavError(
                f"array shape {a.shape} differs from the volume's {self.array.shape}"
            )
        return Volume(a, self.spacing, self.origin, self.direction)


@contextlib.contextmanager
def _keep_locale():
    """GDCM (SimpleITK's DICOM reader) resets the C locale; put the caller's back."""
    saved = {c: locale.setlocale(c) for c in (locale.LC_CTYPE, locale.LC_NUMERIC)}
    try:
        yield
    finally:
        for c, v in saved.items():
            locale.setlocale(c, v)


def _sitk():
    import SimpleITK as sitk

    return sitk


def _to_volume(img, source: str) -> Volume:
    sitk = _sitk()
    if img.GetNumberOfComponentsPerPixel() != 1:
        raise KneenavError(
            f"{source} has {img.GetNumberOfComponentsPerPixel()} values per voxel (colour or "
            "vector image); give a grey-value CT"
        )
    if img.GetDimension() != 3:
        raise KneenavError(
            f"{source} is a {img.GetDimension()}-D image of size {img.GetSize()}; a CT volume "
            "must be 3-D (for DICOM give the folder holding the whole series)"
        )
    if img.GetSize()[2] < 2:
        raise KneenavError(
            f"{source} holds a single slice (size {img.GetSize()}); give the whole 3-D series"
        )
    arr = sitk.GetArrayFromImage(img)
    D = np.array(img.GetDirection(), dtype=float).reshape(3, 3)
    return Volume(arr, img.GetSpacing(), img.GetOrigin(), D)


def read_volume(path) -> Volume:
    """Read a CT: NIfTI (.nii/.nii.gz), NRRD, MetaImage (.mha/.mhd) or a DICOM series folder."""
    sitk = _sitk()
    p = Path(path)
    if not p.exists():
        raise KneenavError(f"CT not found: {p}")
    if p.is_dir():
        with _keep_locale():
            return _read_dicom(sitk, p)
    try:
        img = sitk.ReadImage(str(p))
    except RuntimeError as exc:
        raise KneenavError(
            f"could not read {p} as an image ({_first_line(exc)}); give NIfTI, NRRD, MetaImage "
            "or a DICOM series folder"
        ) from None
    return _to_volume(img, str(p))


def _read_dicom(sitk, p: Path) -> Volume:
    ids = sitk.ImageSeriesReader.GetGDCMSeriesIDs(str(p))
    if not ids:
        raise KneenavError(f"{p} is a folder without a DICOM series; give a CT file or folder")
    if len(ids) > 1:
        raise KneenavError(
            f"{p} holds {len(ids)} DICOM series; put the CT series in a folder of its own"
        )
    files = sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(p), ids[0])
    if len(files) < 2:
        raise KneenavError(f"the DICOM series in {p} has a single slice; a CT needs several")
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(files)
    try:
        img = reader.Execute()
    except RuntimeError as exc:
        raise KneenavError(
            f"could not read the DICOM series in {p}: {_first_line(exc)}"
        ) from None
    return _to_volume(img, str(p))


def _first_line(exc: Exception) -> str:
    lines = [s.strip() for s in str(exc).splitlines() if s.strip()]
    return lines[-1] if lines else type(exc).__name__


def _to_image(volume: Volume):
    sitk = _sitk()
    img = sitk.GetImageFromArray(volume.array)
    img.SetSpacing(volume.spacing)
    img.SetOrigin(volume.origin)
    img.SetDirection(tuple(volume.direction.ravel()))
    return img


def write_volume(volume: Volume, path) -> Path:
    """Write a volume as NIfTI (.nii/.nii.gz), NRRD or MetaImage (.mha), geometry kept."""
    p = Path(path)
    name = p.name.lower()
    if not name.endswith(WRITE_SUFFIXES):
        raise KneenavError(f"cannot write {p.name}: use one of {', '.join(WRITE_SUFFIXES)}")
    p.parent.mkdir(parents=True, exist_ok=True)
    _sitk().WriteImage(_to_image(volume), str(p), True)
    return p


def write_dicom_series(volume: Volume, folder) -> list[Path]:
    """Write a CT as one DICOM file per slice (signed 16-bit HU), geometry kept.

    Meant for tests and for handing synthetic scans to DICOM viewers.
    """
    sitk = _sitk()
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    stored = np.round(np.asarray(volume.array, dtype=float))
    if stored.min() < -32768 or stored.max() > 32767:
        raise KneenavError("CT values do not fit DICOM's 16-bit storage")
    img = _to_image(Volume(stored.astype(np.int16), volume.spacing, volume.origin,
                           volume.direction))
    D = volume.direction
    orient = "\\".join(f"{v:.10g}" for v in (*D[:, 0], *D[:, 1]))
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    series = "1.2.826.0.1.3680043.2.1125." + str(zlib.crc32(str(out.resolve()).encode()))
    paths = []
    with _keep_locale():
        _write_slices(sitk, img, writer, tags_for=lambda k: _slice_tags(img, k, volume, series,
                                                                         orient),
                      out=out, paths=paths)
    return paths


def _slice_tags(img, k: int, volume: Volume, series: str, orient: str) -> dict:
    pos = img.TransformIndexToPhysicalPoint((0, 0, k))
    return {
        "0008|0060": "CT",
        "0020|000e": series,
        "0020|000d": series + ".1",
        "0020|0037": orient,
        "0020|0032": "\\".join(f"{v:.10g}" for v in pos),
        "0020|0013": str(k + 1),
        "0018|0050": f"{volume.spacing[2]:.10g}",
        "0028|1052": "0",
        "0028|1053": "1",
    }


def _write_slices(sitk, img, writer, tags_for, out: Path, paths: list) -> None:
    for k in range(img.GetDepth()):
        s = img[:, :, k]
        for key, val in tags_for(k).items():
            s.SetMetaData(key, val)
        f = out / f"slice{k:04d}.dcm"
        writer.SetFileName(str(f))
        writer.Execute(s)
        paths.append(f)
