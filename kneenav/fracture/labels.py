"""Fracture pieces given as a label volume (NIfTI/NRRD) instead of closed meshes.

One label volume holds the proximal fragment, the distal fragment and the comminution
pieces as voxel labels (default :data:`DEFAULT_LABELS`: proximal 1, distal 2, comminution
every other non-zero label). Each label becomes a closed surface in patient LPS (mm) by
the CT layer's marching cubes (:func:`kneenav.ct.bone_surface` on the label's mask, after a
light Gaussian smoothing that turns the voxel staircase of a fracture face into a
near-planar patch), and its volume is also counted in voxels, for a leg length from voxel
counts beside the mesh-based one. :func:`voxelize` writes closed meshes back as labels (the
simulator's ``--labels``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from ..ct import bone_surface
from ..errors import KneenavError
from ..volume import Volume
from .leg_length import leg_length_mm
from .malalignment import MalalignmentResult, malalignment

__all__ = ["DEFAULT_LABELS", "SMOOTH_SIGMA_MM", "SLAB_MM", "LabelPieces", "LabelMalalignment",
           "label_pieces", "label_malalignment", "voxelize", "slab_area_mm2"]

#: default label values: proximal, distal; comminution None = every other non-zero label
DEFAULT_LABELS = {"proximal": 1, "distal": 2, "comminution": None}
#: Gaussian smoothing of each label's mask before marching cubes (mm)
SMOOTH_SIGMA_MM = 1.0
#: fraction of the marching-cubes triangles kept for registration
KEEP_FACES = 0.3
#: thickness of the slab next to each gap-bordering full section whose voxels give its
#: area (mm)
SLAB_MM = 4.0


@dataclass(frozen=True, eq=False)
class LabelPieces:
    """The pieces of one label volume: closed meshes (LPS mm) and voxel masks."""

    proximal: trimesh.Trimesh
    distal: trimesh.Trimesh
    comminution: tuple
    masks: dict  #: label value -> boolean mask (z, y, x) of the volume
    labels: dict  #: "proximal" / "distal" -> label value, "comminution" -> tuple of values
    volume: Volume  #: the label volume's geometry (its array is the label map)

    @property
    def voxel_mm3(self) -> float:
        return float(np.prod(self.volume.spacing))

    def comminution_voxel_volume_mm3(self) -> float:
        """The comminution's volume from voxel counts (mm^3)."""
        n = sum(int(np.count_nonzero(self.masks[v])) for v in self.labels["comminution"])
        return n * self.voxel_mm3


def _label_value(v, name: str) -> int:
    try:
        iv = int(v)
    except (TypeError, ValueError):
        raise KneenavError(f"the {name} label must be an integer, got {v!r}") from None
    if iv != v or iv <= 0:
        raise KneenavError(f"the {name} label must be a positive integer, got {v!r}")
    return iv


def _decimated(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Marching cubes gives ~3 triangles per mm^2; keep ``KEEP_FACES`` of them (quadric
    decimation keeps the volume to 0.01 %), the original when that would open it."""
    import fast_simplification

    V, F = fast_simplification.simplify(mesh.vertices, mesh.faces, 1.0 - KEEP_FACES)
    out = trimesh.Trimesh(V, F, process=True)
    return out if out.is_watertight and len(out.faces) else mesh


def _piece(volume: Volume, mask: np.ndarray, name: str, sigma_mm: float | None):
    field = volume.with_array(mask.astype(np.float32))
    try:
        surf = bone_surface(field, (0.5,), smooth_sigma_mm=sigma_mm, fill=True)
    except KneenavError as exc:
        raise KneenavError(f"the {name} label gives no closed surface ({exc}); is the label "
                           "a solid piece of bone?") from None
    mesh = surf.mesh
    if not mesh.is_watertight:
        raise KneenavError(f"the {name} label's surface is not closed; check the segmentation")
    return _decimated(mesh)


def label_pieces(volume: Volume, proximal: int = 1, distal: int = 2,
                 comminution=None, *, smooth_sigma_mm: float | None = SMOOTH_SIGMA_MM
                 ) -> LabelPieces:
    """Closed meshes (LPS mm) of the labelled pieces of a fracture.

    ``comminution``: a label value or a list of them (None: every non-zero label other
    than the two fragments'; an empty list: no comminution). A label named explicitly must
    hold voxels; the label map must hold integers.
    """
    if not isinstance(volume, Volume):
        raise KneenavError(f"expected a label Volume, got {type(volume).__name__}")
    a = np.asarray(volume.array)
    if not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.bool_)):
        if not np.isfinite(a).all() or not np.array_equal(a, np.round(a)):
            raise KneenavError("the label volume holds non-integer values: is it a CT rather "
                               "than a label map? give the segmentation's labels")
    a = a.astype(np.int64)
    p, d = _label_value(proximal, "proximal"), _label_value(distal, "distal")
    present = set(int(v) for v in np.unique(a)) - {0}
    if not present:
        raise KneenavError("the label volume is empty (every voxel is 0): give the "
                           "segmentation holding the fracture's pieces")
    if comminution is None:
        comm = tuple(sorted(present - {p, d}))
    else:
        vals = [comminution] if np.isscalar(comminution) else list(comminution)
        comm = tuple(_label_value(v, "comminution") for v in vals)
    named = {"proximal": (p,), "distal": (d,), "comminution": comm}
    seen: dict = {}
    for name, vs in named.items():
        for v in vs:
            if v in seen:
                raise KneenavError(f"label {v} is given as both {seen[v]} and {name}")
            seen[v] = name
            if v not in present:
                have = ", ".join(str(x) for x in sorted(present)) or "none"
                raise KneenavError(f"the {name} label {v} has no voxel in the volume (labels "
                                   f"present: {have}); give --label-{name} with the right value")
    masks = {v: a == v for v in seen}
    prox = _piece(volume, masks[p], "proximal", smooth_sigma_mm)
    dist = _piece(volume, masks[d], "distal", smooth_sigma_mm)
    # the comminution's faces are never registered: unsmoothed, its volume is not shrunk
    pieces = tuple(_piece(volume, masks[v], f"comminution {v}", None) for v in comm)
    return LabelPieces(prox, dist, pieces, masks, {"proximal": p, "distal": d,
                                                   "comminution": comm}, volume)


@dataclass(frozen=True, eq=False)
class LabelMalalignment:
    """The malalignment measured from a label volume, with the leg length from voxel counts."""

    result: MalalignmentResult  #: the mesh pipeline's result on the labels' surfaces
    pieces: LabelPieces
    leg_length_voxels_mm: float  #: comminution voxels / mean voxel-counted section area
    section_areas_voxels_mm2: tuple
    comminution_volume_voxels_mm3: float

    @property
    def accepted(self) -> bool:
        """The mesh pipeline's verdict (:attr:`MalalignmentResult.accepted`)."""
        return self.result.accepted

    def as_dict(self) -> dict:
        """``malalignment.json`` (the mesh pipeline's keys) plus the voxel-count values."""
        return {**self.result.as_dict(), "input": "labels",
                "labels": {k: list(v) if isinstance(v, tuple) else v
                           for k, v in self.pieces.labels.items()},
                "voxel_size_mm": list(self.pieces.volume.spacing),
                "leg_length_voxels_mm": self.leg_length_voxels_mm,
                "section_areas_voxels_mm2": list(self.section_areas_voxels_mm2),
                "comminution_volume_voxels_mm3": self.comminution_volume_voxels_mm3}


def label_malalignment(volume: Volume, side: str, atlas=None, *, proximal: int = 1,
                       distal: int = 2, comminution=None,
                       smooth_sigma_mm: float | None = SMOOTH_SIGMA_MM,
                       plane_tolerance_mm: float | None = None,
                       **kwargs) -> LabelMalalignment:
    """:func:`kneenav.fracture.malalignment.malalignment` of a label volume's pieces.

    The fragments' surfaces are registered with near-planar fracture faces; leg length is
    also given from voxel counts: the comminution's voxels over the mean area of the two
    gap-bordering full sections, each counted in a ``SLAB_MM`` slab beside the section
    (proximal above, distal below, in the case frame after reduction).
    ``plane_tolerance_mm``: of the near-planar fracture faces (default
    :data:`kneenav.fracture.frame.PLANE_TOLERANCE_MM`; larger for rough fracture surfaces).
    """
    pieces = label_pieces(volume, proximal, distal, comminution,
                          smooth_sigma_mm=smooth_sigma_mm)
    r = malalignment(pieces.proximal, pieces.distal, list(pieces.comminution), side, atlas,
                     near_planar=True if plane_tolerance_mm is None else plane_tolerance_mm,
                     **kwargs)
    lp, ld = r.section_levels_mm
    to_f = r.input_to_frame
    a_p = slab_area_mm2(pieces.masks[pieces.labels["proximal"]], volume, to_f, lp,
                        lp + SLAB_MM)
    a_d = slab_area_mm2(pieces.masks[pieces.labels["distal"]], volume,
                        r.distal_reduction @ to_f, ld - SLAB_MM, ld)
    v = pieces.comminution_voxel_volume_mm3()
    return LabelMalalignment(r, pieces, leg_length_mm(v, [a_p, a_d]), (a_p, a_d), v)


def slab_area_mm2(mask: np.ndarray, volume: Volume, to_frame: np.ndarray, z_from: float,
                  z_to: float) -> float:
    """Mean cross-section area (mm^2) of a labelled piece between two frame-z levels, from
    voxel counts: the voxels whose centres ``to_frame`` (LPS -> frame, 4 x 4) places in
    the slab, times the voxel volume, over the slab's thickness (Cavalieri)."""
    lo, hi = sorted((float(z_from), float(z_to)))
    if not hi - lo > 0:
        raise KneenavError("the section slab must have a positive thickness")
    kji = np.argwhere(mask)
    if not len(kji):
        return 0.0
    T = to_frame @ volume.ijk_to_lps
    z = kji[:, ::-1] @ T[2, :3] + T[2, 3]
    n = int(np.count_nonzero((z >= lo) & (z < hi)))
    return n * float(np.prod(volume.spacing)) / (hi - lo)


def voxelize(meshes, values, spacing_mm: float = 0.8, margin_mm: float = 3.0) -> Volume:
    """A label volume (axis-aligned, LPS mm) of closed meshes: a voxel takes a mesh's label
    when its centre lies inside it (each axial slice's section polygons rasterised)."""
    import shapely

    if not spacing_mm > 0:
        raise KneenavError(f"the voxel size must be positive, got {spacing_mm}")
    meshes = list(meshes)
    values = [_label_value(v, "piece") for v in values]
    if len(meshes) != len(values) or not meshes:
        raise KneenavError("give one label value per mesh")
    lo = np.min([m.bounds[0] for m in meshes], axis=0) - margin_mm
    hi = np.max([m.bounds[1] for m in meshes], axis=0) + margin_mm
    n = np.ceil((hi - lo) / spacing_mm).astype(int) + 1
    labels = np.zeros(n[::-1], np.uint8 if max(values) < 256 else np.uint16)
    for mesh, v in zip(meshes, values, strict=True):
        if not mesh.is_watertight:
            raise KneenavError(f"the piece of label {v} is not a closed mesh")
        i0, j0, k0 = np.maximum(np.floor((mesh.bounds[0] - lo) / spacing_mm).astype(int), 0)
        i1, j1, k1 = np.minimum(np.ceil((mesh.bounds[1] - lo) / spacing_mm).astype(int) + 1, n)
        X, Y = np.meshgrid(lo[0] + spacing_mm * np.arange(i0, i1),
                           lo[1] + spacing_mm * np.arange(j0, j1))  # (j, i)
        heights = lo[2] + spacing_mm * np.arange(k0, k1)
        paths = mesh.section_multiplane(plane_origin=[0.0, 0.0, 0.0],
                                        plane_normal=[0.0, 0.0, 1.0], heights=heights)
        for k, z, path in zip(range(k0, k1), heights, paths, strict=True):
            if path is None:
                continue
            P = np.c_[X.ravel(), Y.ravel(), np.full(X.size, z), np.ones(X.size)] @ \
                np.linalg.inv(path.metadata["to_3D"]).T
            inside = np.zeros(X.size, bool)
            for poly in path.polygons_full:
                inside |= shapely.contains_xy(poly, P[:, 0], P[:, 1])
            labels[k, j0:j1, i0:i1][inside.reshape(X.shape)] = v
    return Volume(labels, (spacing_mm,) * 3, tuple(lo), np.eye(3))
