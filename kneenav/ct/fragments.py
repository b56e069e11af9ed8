"""Which bone belongs to which fragment: labelling the pieces of a broken bone in a CT.

Two interchangeable strategies label the bone voxels:

- :class:`SliceSweep`, the published method: slice by slice, each 2-D piece of bone takes
  the label of its nearest neighbours in the previous slice (within ``radius_mm``), a new
  label when it has none; labels that meet are merged.
- :class:`SplitComponents` (default): seeds are the connected components of the bone after
  an opening that cuts thin bridges, at the threshold (raised in steps) where the second
  largest piece is largest, i.e. where the broken ends separate (the crack between touching
  fragments is darker than solid cortex); a seed that still holds two pieces (a wedge whose
  face touches a main fragment's closer than a voxel, where no crack shows) is split by a
  stronger opening within it (:meth:`SplitComponents.split_fused`); every bone voxel then
  goes to the seed its grey-value watershed reaches, so the border follows the crack.

Fragments are numbered by volume, largest first. Pieces smaller than ``min_volume_mm3``
(default :data:`MIN_FRAGMENT_MM3`, 500 mm^3 = 0.5 ml, e.g. a flake of cortex) are flagged
``small`` and left out of the reduction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..errors import KneenavError
from ..volume import Volume
from .surface import bone_field

__all__ = ["MIN_FRAGMENT_MM3", "Fragments", "SliceSweep", "SplitComponents", "fragment_surface",
           "identify_fragments", "label_agreement"]

#: fragments below this volume (mm^3) are flagged small and left out of the reduction
MIN_FRAGMENT_MM3 = 500.0
#: bone boxes of at least this many voxels choose their split threshold on a 2x coarser copy
COARSE_SEARCH_VOXELS = 4_000_000


@dataclass(frozen=True, eq=False)
class Fragments:
    """Fragment labels of a CT (0 = not bone, 1 = the largest fragment, ...)."""

    labels: Volume
    volumes_mm3: tuple[float, ...]  #: per label 1..n
    small: tuple[bool, ...]  #: per label: below the size limit, left out of the reduction
    method: str

    @property
    def main(self) -> tuple[int, ...]:
        """Labels of the fragments that take part in the reduction (largest first)."""
        return tuple(i + 1 for i, s in enumerate(self.small) if not s)


def _ordered(raw: np.ndarray, voxel_mm3: float, min_volume_mm3: float):
    ids, counts = np.unique(raw[raw > 0], return_counts=True)
    order = np.argsort(-counts, kind="stable")
    lut = np.zeros(int(raw.max()) + 1, np.int32)
    lut[ids[order]] = np.arange(1, len(ids) + 1)
    vols = tuple(float(c * voxel_mm3) for c in counts[order])
    return lut[raw], vols, tuple(v < min_volume_mm3 for v in vols)


class SliceSweep:
    """The paper's sweep along the slices with a nearest-neighbour (KD-tree) label transfer."""

    name = "slice-sweep"

    def __init__(self, radius_mm: float = 1.5) -> None:
        if not radius_mm > 0:
            raise KneenavError("radius_mm must be a positive distance in mm")
        self.radius_mm = float(radius_mm)

    def __call__(self, volume: Volume, mask: np.ndarray) -> np.ndarray:
        sx, sy, _ = volume.spacing
        parent: list[int] = [0]

        def find(a: int) -> int:
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = parent[a]
            return a

        out = np.zeros(mask.shape, np.int32)
        prev_tree, prev_lab = None, None
        for k in range(mask.shape[0]):
            comp, n = ndimage.label(mask[k])
            if n == 0:
                prev_tree = None
                continue
            jj, ii = np.nonzero(comp)
            xy = np.stack([ii * sx, jj * sy], 1)
            lab_here = np.zeros(len(xy), np.int32)
            if prev_tree is not None:
                d, idx = prev_tree.query(xy, distance_upper_bound=self.radius_mm)
                hit = np.isfinite(d)
                near = np.zeros(len(xy), np.int32)
                near[hit] = prev_lab[idx[hit]]
            else:
                near = np.zeros(len(xy), np.int32)
            c = comp[jj, ii]
            for piece in range(1, n + 1):
                sel = c == piece
                found = {find(int(x)) for x in np.unique(near[sel]) if x > 0}
                if not found:
                    parent.append(len(parent))
                    lab = len(parent) - 1
                else:
                    lab = min(found)
                    for other in found:
                        parent[other] = lab
                lab_here[sel] = lab
            out[k, jj, ii] = lab_here
            prev_tree, prev_lab = cKDTree(xy), lab_here
        roots = np.array([find(i) for i in range(len(parent))], np.int32)
        return roots[out]


class SplitComponents:
    """Connected components after an opening, threshold raised until the pieces separate."""

    name = "split-components"

    def __init__(self, opening_mm: float = 1.0, max_threshold_hu: float = 1500.0,
                 step_hu: float = 150.0, seed_fraction: float = 0.05,
                 separation_fraction: float = 0.6, fused_openings_mm=(1.0, 1.2),
                 fused_raises_hu=(150.0, 300.0, 450.0, 600.0), fused_keep: float = 0.6,
                 fused_cover: float = 0.9, fused_reach_mm: float = 30.0) -> None:
        if not opening_mm >= 0:
            raise KneenavError("opening_mm must be a non-negative radius in mm")
        self.opening_mm = float(opening_mm)
        self.max_threshold_hu = float(max_threshold_hu)
        self.step_hu = float(step_hu)
        #: seeds smaller than this fraction of the second-largest piece are not fragments
        self.seed_fraction = float(seed_fraction)
        #: thresholds whose second-largest piece keeps this fraction of its largest size
        #: compete on their number of sizeable pieces (a wedge). 0.8 merged the wedge into a
        #: main fragment in 2 of the 6 simulated wedge cases at 60 HU noise (it separates at
        #: 1300 HU, where the second piece keeps 67-73%); 0.5-0.8 pick the same threshold
        #: in all 24 two-fragment study cases, 0.6 and 0.8 in 5 whole-femur scans
        self.separation_fraction = float(separation_fraction)
        #: a seed that still holds two pieces (a wedge fused to a main fragment where their
        #: faces touch, the crack thinner than a voxel) is split at the weakest of these
        #: (opening radius mm, threshold raise HU) settings, radius first. A 1.6 mm opening
        #: also split plain main fragments of 1 mm-voxel scans while they kept 62% of
        #: their voxels; the study's case 11 wedge comes off at 1.2 mm, +450 HU, keeping 80%
        self.fused_openings_mm = tuple(float(x) for x in fused_openings_mm)
        self.fused_raises_hu = tuple(float(x) for x in fused_raises_hu)
        #: ... where the stronger setting keeps this share of the seed's voxels (the seed
        #: holds, it does not crumble) and its sizeable pieces this share of what is left;
        #: in the 36 study scans (0.8 mm) plain fragments split at these settings only when
        #: they kept <= 34% (at 1.6-2.0 mm openings <= 55%)
        self.fused_keep = float(fused_keep)
        self.fused_cover = float(fused_cover)
        #: ... and a piece split off must come this close (mm) to another seed: case 11's
        #: wedge comes within 2.7 mm of the distal fragment; the ends that come apart at
        #: +150 HU in whole-femur scans (the 1.5 mm cortex there) lie >= 124 mm from it
        self.fused_reach_mm = float(fused_reach_mm)
        if not (all(r >= 0 for r in self.fused_openings_mm) and 0 <= self.fused_keep <= 1
                and 0 <= self.fused_cover <= 1):
            raise KneenavError("fused_openings_mm must be non-negative radii in mm and "
                               "fused_keep, fused_cover shares between 0 and 1")

    def _ball(self, volume: Volume, radius_mm: float | None = None) -> np.ndarray:
        rad = self.opening_mm if radius_mm is None else radius_mm
        r = [max(int(np.floor(rad / s)), 0) for s in volume.spacing[::-1]]
        g = np.ogrid[tuple(slice(-n, n + 1) for n in r)]
        s = volume.spacing[::-1]
        return sum((gi * si) ** 2 for gi, si in zip(g, s, strict=True)) <= rad**2 + 1e-9

    def split_fused(self, volume: Volume, seeds: np.ndarray, threshold_hu: float,
                    min_volume_mm3: float) -> np.ndarray:
        """Seeds with each seed that holds a wedge split in two.

        Where a wedge's face touches a main fragment's (closer than a voxel) the crack is as
        bright as cortex and the opening keeps a bridge. Each seed is opened more strongly
        within itself (radius ``fused_openings_mm``, threshold raised by
        ``fused_raises_hu``); at the weakest setting that leaves pieces of at least
        ``min_volume_mm3`` while the seed keeps ``fused_keep`` of its voxels and those
        pieces ``fused_cover`` of what is left (a seed that crumbles is not split), each
        piece but the largest that comes within ``fused_reach_mm`` of another seed (a wedge
        lies in the fracture; the ends of a whole femur, whose thin cortex comes apart
        first, do not) becomes a seed of its own. Returns new seeds (0 background, 1..n).
        """
        v = np.asarray(volume.array, np.float32)
        voxel = float(np.prod(volume.spacing))
        mm = np.asarray(volume.spacing[::-1], float)  # array axes (k, j, i)
        edge = (seeds > 0) & ~ndimage.binary_erosion(seeds > 0)
        edge_ijk = np.argwhere(edge)
        edge_lab = seeds[edge]
        out = np.zeros(seeds.shape, np.int32)
        n_out = 0
        for lab, box in enumerate(ndimage.find_objects(seeds), start=1):
            if box is None:
                continue
            own = seeds[box] == lab
            others = edge_ijk[edge_lab != lab] * mm
            tree = cKDTree(others) if len(others) else None
            corner = np.array([s.start for s in box])

            def near(piece, tree=tree, corner=corner):
                if tree is None:
                    return False
                d, _ = tree.query((np.argwhere(piece)[::5] + corner) * mm,
                                  distance_upper_bound=self.fused_reach_mm)
                return bool(np.isfinite(d).any())

            split = self._pieces(v[box], own, voxel, threshold_hu, min_volume_mm3, volume,
                                 near)
            sub = out[box]
            n_out += 1
            if split is None:
                sub[own] = n_out
                continue
            sub[split[0]] = n_out
            for p in split[1]:
                n_out += 1
                sub[p] = n_out
        return out

    def _pieces(self, v, own, voxel, threshold_hu, min_volume_mm3, volume, near):
        """(the seed's own pieces, the pieces split off it) of one seed ``own``, or None."""
        total = own.sum()
        for rad in self.fused_openings_mm:
            ball = self._ball(volume, rad)
            for dt in self.fused_raises_hu:
                if threshold_hu + dt > self.max_threshold_hu:
                    break
                m = ndimage.binary_opening(own & (v >= threshold_hu + dt), ball) & own
                kept = m.sum()
                if kept < self.fused_keep * total:
                    break  # a stronger threshold keeps less still
                lab, n = ndimage.label(m)
                if n < 2:
                    continue
                counts = np.bincount(lab.ravel())[1:]
                big = np.flatnonzero(counts * voxel >= min_volume_mm3)
                if len(big) < 2 or counts[big].sum() < self.fused_cover * kept:
                    continue
                largest = big[np.argmax(counts[big])]
                off = [lab == b + 1 for b in big if b != largest and near(lab == b + 1)]
                if off:
                    return m & ~np.any(off, axis=0), off
        return None

    def __call__(self, volume: Volume, mask: np.ndarray, threshold_hu: float,
                 min_volume_mm3: float) -> np.ndarray:
        from skimage.segmentation import watershed

        v = np.asarray(volume.array, np.float32)
        voxel = float(np.prod(volume.spacing))
        ball = self._ball(volume)
        # the threshold at which the second-largest piece is largest: where the broken ends
        # come apart, before thin cortex elsewhere falls apart too; among thresholds within
        # separation_fraction of that, the one with the most sizeable pieces (a wedge), the
        # lowest first
        trials = []
        # the threshold is chosen on a 2x coarser copy of a big bone box (a whole femur; 8x
        # fewer voxels); a scan of the shaft alone is searched at full resolution
        coarse = v.size >= COARSE_SEARCH_VOXELS
        vc = v[::2, ::2, ::2] if coarse else v
        ball_c = self._ball(Volume(vc, tuple(2 * x for x in volume.spacing))) if coarse else ball
        voxel_c = voxel * (8 if coarse else 1)
        for t in np.arange(threshold_hu, self.max_threshold_hu + 1e-9, self.step_hu):
            m = vc >= t
            if ball_c.size > 1:
                m = ndimage.binary_opening(m, ball_c)
            lab, n = ndimage.label(m)
            if not n:
                break
            counts = np.bincount(lab.ravel())[1:] * voxel_c
            second = float(np.sort(counts)[-2]) if n > 1 else 0.0
            floor = max(min_volume_mm3, self.seed_fraction * second)
            big = np.flatnonzero(counts >= floor) + 1
            trials.append((second, len(big), t))
        seeds = None
        if trials:
            top = max(tr[0] for tr in trials)
            _, _, t = max((tr for tr in trials if tr[0] >= self.separation_fraction * top),
                          key=lambda tr: (tr[1], -tr[2]))
            m = v >= t
            if ball.size > 1:
                m = ndimage.binary_opening(m, ball)
            lab, n = ndimage.label(m)
            counts = np.bincount(lab.ravel())[1:] * voxel
            second = float(np.sort(counts)[-2]) if n > 1 else 0.0
            big = np.flatnonzero(counts >= max(min_volume_mm3, self.seed_fraction * second)) + 1
            keep = np.zeros(n + 1, np.int32)
            keep[big] = np.arange(1, len(big) + 1)
            seeds = keep[lab]
        if seeds is None or seeds.max() == 0:
            seeds, _ = ndimage.label(mask)
        elif self.fused_openings_mm and self.fused_raises_hu:
            seeds = self.split_fused(volume, seeds, float(t), min_volume_mm3)
        smooth = ndimage.gaussian_filter(v, 0.7)
        out = watershed(-smooth, markers=seeds, mask=mask).astype(np.int32)
        # pieces no seed reaches (flakes below the size limit) keep labels of their own
        rest, n_rest = ndimage.label(mask & (out == 0))
        out[rest > 0] = rest[rest > 0] + out.max()
        return out


def identify_fragments(volume: Volume, threshold_hu: float = 700.0, *, method=None,
                       min_volume_mm3: float = MIN_FRAGMENT_MM3) -> Fragments:
    """Label the fragments of the bone in a CT (see the module docstring for the methods)."""
    method = SplitComponents() if method is None else method
    full_mask = bone_field(volume, threshold_hu) >= 0
    # work inside the bone's bounding box (a whole CT is mostly air and soft tissue)
    box = tuple(slice(max(s.start - 2, 0), s.stop + 2) for s in ndimage.find_objects(
        full_mask.astype(np.int8))[0])
    sub = Volume(volume.array[box], volume.spacing, volume.origin, volume.direction)
    mask = full_mask[box]
    if isinstance(method, SplitComponents):
        raw_sub = method(sub, mask, threshold_hu, min_volume_mm3)
    else:
        raw_sub = method(sub, mask)
    raw = np.zeros(volume.array.shape, np.int32)
    raw[box] = raw_sub
    # voxels a seed never reached (rare: isolated specks) stay unlabelled
    labels, vols, small = _ordered(raw, float(np.prod(volume.spacing)), min_volume_mm3)
    if not vols:
        raise KneenavError(f"no bone above {threshold_hu:g} HU to split into fragments")
    return Fragments(volume.with_array(labels.astype(np.int16)), vols, small, method.name)


def label_agreement(points_lps: np.ndarray, predicted: Volume, truth: Volume) -> float:
    """Fraction of points (e.g. surface vertices) whose fragment matches the truth.

    Each point takes the label of the nearest labelled voxel in either volume; predicted
    labels are matched to truth labels by their largest overlap.
    """
    def nearest_label(vol: Volume) -> np.ndarray:
        lab = np.asarray(vol.array)
        idx = ndimage.distance_transform_edt(lab == 0, return_distances=False,
                                             return_indices=True)
        ijk = np.rint(points_lps @ vol.lps_to_ijk[:3, :3].T + vol.lps_to_ijk[:3, 3]).astype(int)
        ijk = np.clip(ijk, 0, np.array(lab.shape[::-1]) - 1)
        k, j, i = ijk[:, 2], ijk[:, 1], ijk[:, 0]
        return lab[idx[0][k, j, i], idx[1][k, j, i], idx[2][k, j, i]]

    p, t = nearest_label(predicted), nearest_label(truth)
    both = (predicted.array > 0) & (truth.array > 0)
    pa, ta = predicted.array[both].astype(np.int64), truth.array[both].astype(np.int64)
    mapping = {}
    for lab in np.unique(pa):
        vals, counts = np.unique(ta[pa == lab], return_counts=True)
        mapping[int(lab)] = int(vals[np.argmax(counts)])
    mapped = np.array([mapping.get(int(x), -1) for x in p])
    return float(np.mean(mapped == t))


def fragment_surface(volume: Volume, fragments: Fragments, label: int,
                     threshold_hu: float = 700.0, *, fill: bool = False):
    """Marching-cubes surface (trimesh, LPS mm) of one fragment, grey values kept.

    The iso-surface is taken on the CT values within two voxels of the fragment's labels and
    away from every other fragment, so touching fragments get surfaces of their own. The
    marrow canal is not filled (``fill=False``): the broken end shows the true fracture
    faces of the cortex rather than a cap where the canal happens to close.
    """
    from .surface import bone_surface

    lab = np.asarray(fragments.labels.array)
    if not 1 <= label <= len(fragments.volumes_mm3):
        raise KneenavError(f"no fragment {label}: the CT has {len(fragments.volumes_mm3)}")
    own = lab == label
    box = tuple(slice(max(s.start - 3, 0), s.stop + 3)
                for s in ndimage.find_objects(own.astype(np.int8))[0])
    own_b, lab_b = own[box], lab[box]
    near = ndimage.binary_dilation(own_b, iterations=2) & ((lab_b == 0) | own_b)
    v = np.where(near, np.asarray(volume.array[box], np.float32), np.float32(-1000.0))
    origin = volume.ijk_to_lps @ np.array([box[2].start, box[1].start, box[0].start, 1.0])
    sub = Volume(v, volume.spacing, origin[:3], volume.direction)
    return bone_surface(sub, threshold_hu, fill=fill).mesh
