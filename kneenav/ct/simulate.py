"""Synthetic fractured CT of a real femur, with ground truth.

The femur mesh is placed in a CT grid (its own coordinates taken as patient LPS, mm) and
broken across the shaft by one rough cut (``oblique``, ``transverse``) or two (``wedge``: a
third, butterfly fragment). Each cut is a plane plus a random relief of 1-3 mm; both fragments
share it, so the broken faces interlock as real ones do. The distal fragment is then moved by
a known rigid motion (python-fcl checks that no two pieces overlap; they are pulled apart
along the shaft when needed) and the scene is voxelised with partial volume: cortical shell,
marrow in the shaft and cancellous bone at the ends, soft tissue around the bone, air
outside, a Gaussian point-spread and Gaussian noise.

Truth: the per-voxel fragment labels (1 proximal, 2 distal, 3 wedge) and ``reduction``, the
4 x 4 that carries the distal fragment from its scanned pose to its reduced (unbroken) pose.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from ..errors import KneenavError
from ..surface import Surface, collision_object
from ..transforms import apply, invert, random_unit_vector, rotation_about_axis
from ..volume import Volume

__all__ = ["FRACTURES", "DISPLACEMENTS", "Tissue", "Cut", "FractureCase", "simulate_fracture",
           "LABEL_NAMES"]

FRACTURES = ("oblique", "transverse", "wedge")
#: ``fracture="none"`` scans the unbroken bone (the reference for surface accuracy)
#: displacement class -> (max translation mm, max rotation deg) of the distal fragment
DISPLACEMENTS = {"small": (5.0, 5.0), "large": (20.0, 30.0)}
LABEL_NAMES = {1: "proximal", 2: "distal", 3: "wedge"}


@dataclass(frozen=True)
class Tissue:
    """Grey values (HU) and thicknesses of the synthetic scan."""

    cortex_hu: float = 1500.0
    cancellous_hu: float = 300.0
    marrow_hu: float = 20.0
    soft_tissue_hu: float = 40.0
    air_hu: float = -1000.0
    shaft_cortex_mm: float = 4.0
    end_cortex_mm: float = 1.5
    #: fraction of the bone's length at each end that is cancellous inside
    end_fraction: float = 0.18
    #: soft tissue reaches this far (mm) beyond the bone's widest radius
    soft_tissue_mm: float = 20.0


@dataclass(frozen=True)
class Cut:
    """A rough fracture face: plane (point, unit normal towards proximal) plus a relief field."""

    point: np.ndarray
    normal: np.ndarray
    amplitude_mm: float
    _k: np.ndarray = field(repr=False)  # wave vectors (1/mm) in the plane's (u, v) basis
    _phase: np.ndarray = field(repr=False)
    _w: np.ndarray = field(repr=False)

    @classmethod
    def random(cls, point, normal, amplitude_mm: float, rng: np.random.Generator) -> Cut:
        n = np.asarray(normal, float) / np.linalg.norm(normal)
        m = 8
        wavelength = rng.uniform(4.0, 14.0, m)
        ang = rng.uniform(0, 2 * np.pi, m)
        k = (2 * np.pi / wavelength)[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
        w = rng.normal(size=m)
        phase = rng.uniform(0, 2 * np.pi, m)
        return cls(np.asarray(point, float), n, float(amplitude_mm), k, phase, w / np.abs(w).sum())

    def _basis(self) -> tuple[np.ndarray, np.ndarray]:
        a = np.array([1.0, 0, 0]) if abs(self.normal[0]) < 0.9 else np.array([0, 1.0, 0])
        u = np.cross(self.normal, a)
        u /= np.linalg.norm(u)
        return u, np.cross(self.normal, u)

    def relief(self, X: np.ndarray) -> np.ndarray:
        u, v = self._basis()
        d = X - self.point
        uv = np.stack([d @ u, d @ v], 1)
        return self.amplitude_mm * (np.sin(uv @ self._k.T + self._phase) @ self._w)

    def side(self, X: np.ndarray) -> np.ndarray:
        """Approximately the signed distance (mm) to the rough face; > 0 on the proximal side."""
        return (X - self.point) @ self.normal - self.relief(X)


@dataclass(frozen=True, eq=False)
class FractureCase:
    """A synthetic fractured CT and its truth."""

    ct: Volume
    labels: Volume  #: uint8: 0 none, 1 proximal, 2 distal, 3 wedge
    reduction: np.ndarray  #: distal fragment, scanned pose -> reduced pose (LPS mm)
    fracture: str
    displacement: str
    cuts: tuple[Cut, ...]
    shaft_axis: np.ndarray  #: unit, towards the hip
    info: dict

    def truth_dict(self) -> dict:
        return {
            "transform": self.reduction.tolist(),
            "convention": "carries the distal fragment from its scanned pose to its reduced pose;"
                          " CT patient coordinates (LPS, mm)",
            "fracture": self.fracture,
            "displacement": self.displacement,
            "labels": {str(k): v for k, v in LABEL_NAMES.items()},
            "shaft_axis": self.shaft_axis.tolist(),
            "cuts": [{"point": c.point.tolist(), "normal": c.normal.tolist(),
                      "relief_amplitude_mm": c.amplitude_mm} for c in self.cuts],
            **self.info,
        }


def _cuts(kind: str, center, axis, lateral, rng) -> tuple[Cut, ...]:
    amp = rng.uniform(1.0, 3.0)
    if kind == "transverse":
        n = axis + rng.normal(scale=0.05, size=3)
        return (Cut.random(center, n, amp, rng),)
    side = np.cross(axis, lateral)
    side /= np.linalg.norm(side)
    d = np.cos(rng.uniform(0, 2 * np.pi)) * lateral + np.sin(rng.uniform(0, 2 * np.pi)) * side
    d -= (d @ axis) * axis
    d /= np.linalg.norm(d)
    if kind == "oblique":
        a = np.radians(rng.uniform(30.0, 45.0))
        return (Cut.random(center, np.cos(a) * axis + np.sin(a) * d, amp, rng),)
    a = np.radians(rng.uniform(28.0, 35.0))
    # two faces meeting along a line through the shaft: the wedge lies between them on +d
    apex = center + 3.0 * d
    return (Cut.random(apex, np.cos(a) * axis + np.sin(a) * d, amp, rng),
            Cut.random(apex, np.cos(a) * axis - np.sin(a) * d, amp, rng))


def _pieces(cuts: tuple[Cut, ...], X: np.ndarray) -> dict[int, np.ndarray]:
    """Signed 'outside' distance of each piece's half-space (<= 0 inside), unbroken pose."""
    if not cuts:
        return {1: np.full(len(X), -np.inf)}
    c1 = cuts[0].side(X)
    if len(cuts) == 1:
        return {1: -c1, 2: c1}
    c2 = cuts[1].side(X)
    return {1: -c1, 2: np.maximum(c1, c2), 3: np.maximum(c1, -c2)}


class _Field:
    """Signed distance to the femur (mm, < 0 inside): coarse grid + exact values near the bone."""

    def __init__(self, surface: Surface, band_mm: float, coarse_mm: float = 3.0, region=None):
        self.surface = surface
        V = surface.vertices if region is None else surface.vertices[region]
        lo, hi = V.min(0) - 2 * coarse_mm, V.max(0) + 2 * coarse_mm
        self.lo, self.h = lo, coarse_mm
        axes = [np.arange(lo[i], hi[i] + coarse_mm, coarse_mm) for i in range(3)]
        G = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        self.grid = surface.signed_distance(G).reshape([len(a) for a in axes])
        self.band = band_mm + 2 * coarse_mm

    def __call__(self, X: np.ndarray) -> np.ndarray:
        idx = ((X - self.lo) / self.h).T
        d = ndimage.map_coordinates(self.grid, idx, order=1, mode="nearest")
        outside = ((X < self.lo) | (X > self.lo + self.h * (np.array(self.grid.shape) - 1))).any(1)
        d[outside] = np.maximum(d[outside], self.band + 1.0)
        near = np.flatnonzero(np.abs(d) < self.band)
        if len(near):
            d[near] = self.surface.signed_distance(X[near])
        return d


def simulate_fracture(
    surface: Surface,
    fracture: str = "oblique",
    displacement: str = "small",
    *,
    rng: np.random.Generator,
    voxel_mm: float = 0.8,
    crop_mm: float | None = None,
    shape: tuple[int, int, int] | None = None,
    psf_mm: float = 0.5,
    noise_hu: float = 20.0,
    tissue: Tissue = Tissue(),
    landmarks=None,
    max_tries: int = 50,
) -> FractureCase:
    """Break ``surface`` (a whole femur), displace the distal fragment and scan it.

    ``crop_mm`` keeps only the shaft within that distance of the fracture (small, fast test
    scans); ``shape`` (x, y, z voxel counts, e.g. 512 x 512 x 637) fixes the scan grid centred
    on the bone. ``landmarks`` (kneenav.anatomy) are detected when not given.
    """
    if fracture not in FRACTURES + ("none",):
        raise KneenavError(f"unknown fracture {fracture!r}; choose one of {', '.join(FRACTURES)}")
    if displacement not in DISPLACEMENTS:
        raise KneenavError(f"unknown displacement {displacement!r}; choose small or large")
    checks = (("voxel_mm", voxel_mm, voxel_mm > 0, "positive"),
              ("psf_mm", psf_mm, psf_mm >= 0, "non-negative"),
              ("noise_hu", noise_hu, noise_hu >= 0, "non-negative"),
              ("crop_mm", crop_mm, crop_mm is None or crop_mm > 0, "positive (None: no crop)"))
    for name, value, ok, what in checks:
        if not (ok and (value is None or np.isfinite(value))):
            raise KneenavError(f"{name} must be a finite {what} number, got {value}")
    if landmarks is None:
        from ..anatomy import detect_landmarks

        landmarks = detect_landmarks(surface)
    hip, knee = np.asarray(landmarks.hip_center), np.asarray(landmarks.knee_center)
    axis = np.asarray(landmarks.anatomic_axis_direction, float)
    axis = axis if axis @ (hip - knee) > 0 else -axis
    p_axis = np.asarray(landmarks.anatomic_axis_point, float)
    length = float((hip - knee) @ axis)
    level = rng.uniform(0.42, 0.58)
    center = p_axis + ((knee + level * (hip - knee) - p_axis) @ axis) * axis
    lateral = np.asarray(landmarks.lateral_direction, float)
    cuts = () if fracture == "none" else _cuts(fracture, center, axis, lateral, rng)

    reach = 40.0 + DISPLACEMENTS[displacement][0]  # the fcl meshes and the moved crop
    region = None
    if crop_mm is not None:
        region = np.abs((surface.vertices - center) @ axis) <= max(crop_mm, 40.0) + reach
    sdf = _Field(surface, band_mm=tissue.shaft_cortex_mm + 2 * voxel_mm, region=region)
    motions, tries = {}, 0
    if cuts:
        motions, tries = _displace(surface, sdf, cuts, center, axis, displacement, rng, max_tries)
    motion = motions.get(2, np.eye(4))

    # ---------------- the scan grid (axis-aligned in the mesh's own frame = LPS)
    V = surface.vertices
    s_along = (V - center) @ axis
    keep = np.ones(len(V), bool) if crop_mm is None else np.abs(s_along) <= crop_mm
    moved = apply(motion, V[keep & (s_along < 0)])
    pts = np.vstack([V[keep], moved]) if len(moved) else V[keep]
    margin = tissue.soft_tissue_mm * 0.6
    lo, hi = pts.min(0) - margin, pts.max(0) + margin
    if crop_mm is not None:  # the crop is along the shaft axis: clamp that extent
        k = int(np.argmax(np.abs(axis)))
        lo[k] = max(lo[k], center[k] - crop_mm * abs(axis[k]))
        hi[k] = min(hi[k], center[k] + crop_mm * abs(axis[k]))
    n = np.ceil((hi - lo) / voxel_mm).astype(int) + 1 if shape is None else np.asarray(shape)
    origin = 0.5 * (lo + hi) - 0.5 * voxel_mm * (n - 1)
    if shape is not None and ((n - 1) * voxel_mm < hi - lo).any():
        raise KneenavError(f"a {tuple(shape)} grid of {voxel_mm} mm voxels cannot hold the bone "
                           f"({np.round(hi - lo).tolist()} mm); use larger voxels")
    b_lo = np.floor((pts.min(0) - 2.0 - origin) / voxel_mm).astype(int) - 1
    b_hi = np.ceil((pts.max(0) + 2.0 - origin) / voxel_mm).astype(int) + 2
    box = (np.clip(b_lo, 0, n), np.clip(b_hi, 0, n))
    hu, labels = _voxelise(surface, sdf, cuts, motions, center, knee, axis, length, tissue,
                           origin, n, voxel_mm, crop_mm, box)
    if psf_mm > 0:
        hu = ndimage.gaussian_filter(hu, psf_mm / voxel_mm, truncate=3.0)
    if noise_hu > 0:
        hu += rng.standard_normal(hu.shape, dtype=np.float32) * np.float32(noise_hu)
    ct = Volume(np.round(hu).astype(np.int16), (voxel_mm,) * 3, origin)
    info = {"translation_mm": float(np.linalg.norm(motion[:3, 3] - (np.eye(3) - motion[:3, :3])
                                                   @ center)),
            "rotation_deg": float(np.degrees(np.arccos(np.clip((np.trace(motion[:3, :3]) - 1) / 2,
                                                               -1, 1)))),
            "fracture_center": center.tolist(), "tries": tries, "voxel_mm": voxel_mm,
            "psf_mm": psf_mm, "noise_hu": noise_hu}
    if 3 in motions:
        info["wedge_reduction"] = invert(motions[3]).tolist()
    return FractureCase(ct, ct.with_array(labels), invert(motion), fracture, displacement,
                        cuts, axis, info)


def _fragment_meshes(sdf: _Field, cuts, center, axis, reach: float, h: float = 1.2):
    """Coarse meshes of each piece near the fracture (unbroken pose), for the fcl check."""
    import trimesh
    from skimage.measure import marching_cubes

    side = np.cross(axis, [1.0, 0, 0] if abs(axis[0]) < 0.9 else [0, 1.0, 0])
    side /= np.linalg.norm(side)
    third = np.cross(axis, side)
    g = np.arange(-reach, reach + h, h)
    radial = np.arange(-45.0, 45.0 + h, h)
    A, B, C = np.meshgrid(radial, radial, g, indexing="ij")
    X = center + A[..., None] * side + B[..., None] * third + C[..., None] * axis
    Xf = X.reshape(-1, 3)
    d = sdf(Xf)
    near = np.flatnonzero(d < h)
    out = {}
    for lab, dist in _pieces(cuts, Xf[near]).items():
        f = d.copy()
        f[near] = np.maximum(d[near], dist)
        f = f.reshape(A.shape)
        f = np.pad(f, 1, constant_values=10.0)
        if (f < 0).sum() < 10:
            continue
        v, faces, _, _ = marching_cubes(f, 0.0, spacing=(h, h, h))
        v = v - h + np.array([radial[0], radial[0], g[0]])
        P = center + v[:, :1] * side + v[:, 1:2] * third + v[:, 2:3] * axis
        out[lab] = trimesh.Trimesh(P, faces, process=False)
    return out


def _collides(objects: dict, motions: dict, moving: int) -> bool:
    """Does piece ``moving`` (at its motion) overlap any other piece (at theirs)?"""
    import fcl

    for lab, o in objects.items():
        M = motions.get(lab, np.eye(4))
        o.setTransform(fcl.Transform(M[:3, :3], M[:3, 3]))
    for lab, o in objects.items():
        if lab != moving and fcl.collide(o, objects[moving], fcl.CollisionRequest(),
                                         fcl.CollisionResult()):
            return True
    return False


def _displace(surface, sdf, cuts, center, axis, displacement, rng, max_tries):
    """Random rigid motions of the moved pieces within the class's limits, no overlap.

    The distal fragment (2) moves by up to the class's limits; a wedge (3) is pushed out
    out of the shaft by 2-8 mm and tilted by 1-3 deg, as a butterfly fragment is.
    """
    t_max, r_max = DISPLACEMENTS[displacement]
    lo = 0.2 if displacement == "small" else 0.25
    meshes = _fragment_meshes(sdf, cuts, center, axis, reach=40.0)
    objects = {k: collision_object(m) for k, m in meshes.items()}
    for tries in range(1, max_tries + 1):
        R = rotation_about_axis(random_unit_vector(rng), rng.uniform(lo, 1.0) * r_max, center)
        t = random_unit_vector(rng) * rng.uniform(lo, 0.8) * t_max
        motions = None
        while np.linalg.norm(t) <= t_max:
            M = R.copy()
            M[:3, 3] += t
            if not _collides(objects, {2: M}, 2):
                motions = {2: M}
                break
            t = t - 0.5 * axis  # pull the distal fragment away from the proximal one
        if motions is None:
            continue
        if 3 not in objects:
            return motions, tries
        c3 = meshes[3].vertices.mean(0)
        out = (c3 - center) - ((c3 - center) @ axis) * axis
        out /= np.linalg.norm(out)
        for _ in range(10):
            W = rotation_about_axis(random_unit_vector(rng), rng.uniform(1.0, 3.0), c3)
            for push in np.arange(2.0, 8.0 + 1e-9, 0.5):
                M3 = W.copy()
                M3[:3, 3] += push * out
                if not _collides(objects, {**motions, 3: M3}, 3):
                    return {**motions, 3: M3}, tries
    raise KneenavError(f"no overlap-free {displacement} displacement found in {max_tries} tries")


def _voxelise(surface, sdf, cuts, motions, center, knee, axis, length, tissue, origin, n, h,
              crop_mm, box):
    """HU and label volumes; the bone is evaluated only inside ``box`` (voxel index range)."""
    n = [int(k) for k in n]
    hu = np.empty(n[::-1], np.float32)
    labels = np.zeros(hu.shape, np.uint8)
    r_bone = np.linalg.norm(np.cross(surface.vertices - center, axis), axis=1).max()
    r_soft2 = np.float32((r_bone + tissue.soft_tissue_mm) ** 2)
    dxyz = [(origin[a] - center[a] + h * np.arange(n[a])).astype(np.float32) for a in range(3)]
    (i0, j0, k0), (i1, j1, k1) = box
    for kz in range(0, n[2], 32):  # slabs of slices keep memory flat on big grids
        ks = np.arange(kz, min(kz + 32, n[2]))
        dx, dy, dz = dxyz[0][None, None, :], dxyz[1][None, :, None], dxyz[2][ks][:, None, None]
        along = axis[0] * dx + axis[1] * dy + axis[2] * dz
        r2 = dx * dx + dy * dy + dz * dz - along * along
        hu[ks[0]:ks[-1] + 1] = np.where(r2 < r_soft2, np.float32(tissue.soft_tissue_hu),
                                        np.float32(tissue.air_hu))
        kin = ks[(ks >= k0) & (ks < k1)]
        if not len(kin) or i1 <= i0 or j1 <= j0:
            continue
        K, J, I = np.meshgrid(kin, np.arange(j0, j1), np.arange(i0, i1), indexing="ij")
        X = origin + h * np.stack([I, J, K], -1).reshape(-1, 3)
        occ, depth = {}, {}
        for k in _pieces(cuts, X[:1]):
            Y = apply(invert(motions[k]), X) if k in motions else X
            d_bone = sdf(Y)
            near = np.flatnonzero(d_bone < h)  # the cut only matters inside the bone
            dist = d_bone.copy()
            dist[near] = np.maximum(d_bone[near], _pieces(cuts, Y[near])[k])
            if crop_mm is not None:
                dist = np.maximum(dist, np.abs((Y - center) @ axis) - crop_mm)
            occ[k] = np.clip(0.5 - dist / h, 0.0, 1.0)
            depth[k] = (-d_bone, (Y - knee) @ axis / length)
        total = np.clip(sum(occ.values()), 0.0, 1.0)
        bone_hu = np.zeros(len(X), np.float32)
        for k, o in occ.items():
            dep, s = depth[k]
            # 0 in the shaft, 1 in the last end_fraction of the bone at either end
            frac_end = np.clip((np.abs(s - 0.5) - 0.5 + tissue.end_fraction) / 0.04, 0.0, 1.0)
            cort = tissue.shaft_cortex_mm + frac_end * (tissue.end_cortex_mm
                                                        - tissue.shaft_cortex_mm)
            inner = tissue.marrow_hu + frac_end * (tissue.cancellous_hu - tissue.marrow_hu)
            val = np.where(dep < cort, tissue.cortex_hu, inner)
            bone_hu += o * val
        sub = (slice(kin[0], kin[-1] + 1), slice(j0, j1), slice(i0, i1))
        back = hu[sub].reshape(-1)
        hu[sub] = (bone_hu + (1.0 - total) * back).reshape(K.shape)
        lab_arr = np.zeros(len(X), np.uint8)
        best = np.full(len(X), 0.5)
        for k, o in occ.items():
            win = o >= best
            lab_arr[win] = k
            best = np.maximum(best, o)
        labels[sub] = lab_arr.reshape(K.shape)
    return hu, labels
