"""The bone surface of a CT: HU thresholds, marching cubes, specks removed, outward normals.

The iso-surface is taken on the grey values themselves (not on a binary mask), so that
marching cubes interpolates between voxels and the surface lies where the scan crosses the
threshold, to a fraction of a voxel. Marrow and cancellous holes inside the bone are filled
slice by slice first, so only the outer surface of each bone piece remains.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy import ndimage

from ..errors import KneenavError
from ..volume import Volume

__all__ = ["DEFAULT_THRESHOLD_HU", "MIN_COMPONENT_MM3", "BoneSurface", "ComponentStats",
           "bone_field", "bone_surface", "crop_to_bone", "write_mesh"]

#: bone is generally above 300 HU (the paper used 1200 HU for the cortical tibia)
DEFAULT_THRESHOLD_HU = 300.0
#: closed surface pieces enclosing less than this (mm^3) are specks (noise, vessels calcified)
MIN_COMPONENT_MM3 = 50.0
#: value given to filled interior voxels, far above any threshold
_INSIDE = 1.0e4


@dataclass(frozen=True)
class ComponentStats:
    """One closed piece of bone surface."""

    area_mm2: float
    volume_mm3: float
    n_faces: int


@dataclass(frozen=True, eq=False)
class BoneSurface:
    """The outer bone surface of a CT in patient coordinates (LPS, mm), outward normals."""

    mesh: trimesh.Trimesh
    components: tuple[ComponentStats, ...]  #: largest volume first
    thresholds_hu: tuple[float, ...]
    removed_specks: int

    @property
    def area_mm2(self) -> float:
        return float(sum(c.area_mm2 for c in self.components))

    @property
    def volume_mm3(self) -> float:
        return float(sum(c.volume_mm3 for c in self.components))


def _fill_slices(mask: np.ndarray) -> np.ndarray:
    """Fill holes in 3-D and then in every axial slice (array axis 0)."""
    filled = ndimage.binary_fill_holes(mask)
    for k in range(filled.shape[0]):
        if filled[k].any():
            filled[k] = ndimage.binary_fill_holes(filled[k])
    return filled


def bone_field(volume: Volume, thresholds_hu=(DEFAULT_THRESHOLD_HU,), *,
               smooth_sigma_mm: float | None = None, fill: bool = True) -> np.ndarray:
    """A float field that is >= 0 exactly where the bone is (thresholds combined by union).

    For each threshold t the field is ``HU - t`` with the enclosed holes (marrow, cancellous
    gaps) raised above zero; several thresholds combine by the maximum, i.e. the union of
    the bone each one finds (a high cortical threshold closed up by a lower one at the
    cancellous ends). ``smooth_sigma_mm`` applies a light Gaussian first.
    """
    ts = tuple(float(t) for t in np.atleast_1d(np.asarray(thresholds_hu, dtype=float)))
    if not ts or not np.isfinite(ts).all():
        raise KneenavError("give at least one finite threshold in HU")
    v = np.asarray(volume.array, dtype=np.float32)
    if smooth_sigma_mm is not None:
        if not smooth_sigma_mm > 0:
            raise KneenavError("smooth_sigma_mm must be a positive width in mm")
        sig = [smooth_sigma_mm / s for s in volume.spacing[::-1]]
        v = ndimage.gaussian_filter(v, sig)
    field = None
    for t in ts:
        f = v - np.float32(t)
        mask = f >= 0
        if not mask.any():
            continue
        if fill:
            inner = _fill_slices(mask) & ~mask
            f[inner] = _INSIDE
        field = f if field is None else np.maximum(field, f)
    if field is None:
        raise KneenavError(
            f"no voxel reaches {min(ts):g} HU (the scan spans {float(v.min()):g} to "
            f"{float(v.max()):g}); is this a CT in Hounsfield units? lower --threshold"
        )
    return field


def _component_stats(mesh: trimesh.Trimesh) -> list[tuple[trimesh.Trimesh, ComponentStats]]:
    out = []
    for part in mesh.split(only_watertight=False):
        with np.errstate(all="ignore"):  # flat specks have no centre of mass; harmless
            vol = float(part.volume)
        if vol < 0:  # marching cubes' winding is fixed per mesh; keep every piece outward
            part.invert()
            vol = -vol
        out.append((part, ComponentStats(float(part.area), vol, len(part.faces))))
    out.sort(key=lambda x: -x[1].volume_mm3)
    return out


def bone_surface(volume: Volume, thresholds_hu=(DEFAULT_THRESHOLD_HU,), *,
                 smooth_sigma_mm: float | None = None,
                 min_component_mm3: float = MIN_COMPONENT_MM3, fill: bool = True) -> BoneSurface:
    """Marching-cubes bone surface of a CT, placed in patient LPS (mm), specks removed.

    ``fill=False`` keeps the inner surfaces (marrow canal, an open broken end) as they are.
    """
    from skimage.measure import marching_cubes

    ts = tuple(float(t) for t in np.atleast_1d(np.asarray(thresholds_hu, dtype=float)))
    if ts and np.isfinite(ts).all() and (smooth_sigma_mm is None or smooth_sigma_mm > 0):
        # a whole CT is mostly air and soft tissue: work on the box around the bone
        reach = 0 if smooth_sigma_mm is None else int(np.ceil(4 * smooth_sigma_mm
                                                              / min(volume.spacing)))
        volume = crop_to_bone(volume, min(ts), margin=2 + reach)
    field = bone_field(volume, ts, smooth_sigma_mm=smooth_sigma_mm, fill=fill)
    # a background border closes pieces that touch the edge of the scan
    field = np.pad(field, 1, mode="constant", constant_values=-_INSIDE)
    try:
        verts, faces, _, _ = marching_cubes(field, 0.0, allow_degenerate=False)
    except (ValueError, RuntimeError) as exc:
        raise KneenavError(f"marching cubes found no bone surface: {exc}") from None
    ijk = verts[:, ::-1] - 1.0  # (k, j, i) of the padded array -> (i, j, k) of the volume
    T = volume.ijk_to_lps
    lps = ijk @ T[:3, :3].T + T[:3, 3]
    mesh = trimesh.Trimesh(lps, faces, process=True)
    parts = _component_stats(mesh)
    kept = [(m, s) for m, s in parts if s.volume_mm3 >= min_component_mm3]
    if not kept:
        raise KneenavError(
            f"only specks above {min(ts):g} HU (largest piece {parts[0][1].volume_mm3:.1f} mm^3 "
            f"< {min_component_mm3:g} mm^3); check the threshold and the scan"
        )
    merged = trimesh.util.concatenate([m for m, _ in kept])
    return BoneSurface(merged, tuple(s for _, s in kept), ts, len(parts) - len(kept))


def crop_to_bone(volume: Volume, threshold_hu: float = DEFAULT_THRESHOLD_HU,
                 margin: int = 4) -> Volume:
    """The part of a CT holding every voxel above the threshold, plus ``margin`` voxels.

    Geometry is kept (the origin moves with the crop), so LPS coordinates are unchanged; a
    whole 512 x 512 x 637 CT is mostly air and soft tissue around a bone this crop keeps.
    """
    a = np.asarray(volume.array)
    idx = []
    for ax in range(3):
        hit = np.flatnonzero(a.max(axis=tuple(x for x in range(3) if x != ax)) >= threshold_hu)
        if not len(hit):
            raise KneenavError(f"no voxel reaches {threshold_hu:g} HU; lower the threshold")
        idx.append(slice(max(hit[0] - margin, 0), hit[-1] + margin + 1))
    k, j, i = idx
    origin = volume.ijk_to_lps @ np.array([i.start, j.start, k.start, 1.0])
    return Volume(volume.array[k, j, i], volume.spacing, origin[:3], volume.direction)


def write_mesh(mesh: trimesh.Trimesh, path) -> Path:
    """Export a bone surface as STL or PLY (binary), coordinates in LPS mm."""
    p = Path(path)
    if p.suffix.lower() not in (".stl", ".ply"):
        raise KneenavError(f"cannot write {p.name}: give a .stl or .ply file name")
    p.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(p)
    return p
