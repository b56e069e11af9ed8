"""Virtual femoral shaft fractures with known ground truth.

From an intact femur: a diaphyseal osteotomy between two parallel cut planes (transverse or
oblique), the removed segment kept as the comminution (optionally split into 2-3 pieces
scattered around the gap), every piece a closed mesh (caps on the cut faces), the distal
fragment displaced by a known malalignment drawn from the ranges of Crookshank et al.'s
Table I, and optionally each fragment cropped to what a 30.5 cm scan around the fracture
sees. No two pieces interpenetrate (python-fcl; resampled when they do). The truth, in the
intact femur's fracture frame (:mod:`kneenav.fracture.frame`), uses the layout of
``malalignment.json`` so any case can be scored by comparing two files.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from ..anatomy.landmarks import FemurLandmarks
from ..errors import KneenavError
from ..io import write_json_atomic
from ..surface import Surface
from ..transforms import invert, rotation_about_axis
from .collision import overlaps
from .decompose import Malalignment, decompose, displacement, recentre
from .frame import fracture_faces, fracture_frame, full_section_level, section_centroid

__all__ = ["FractureCase", "simulate_fracture", "draw_malalignment", "load_case", "cut",
           "GAP_RANGE_MM", "FULL_SECTION_OFFSET_MM"]

#: the paper's fracture gaps (mm)
GAP_RANGE_MM = (7.5, 76.0)
#: the paper's Table I ranges of the distal fragment's malalignment (magnitudes)
TABLE_I = {"x_mm": (0.8, 68.6), "y_mm": (0.35, 54.3), "flexion_extension_deg": (0.0, 13.5),
           "varus_valgus_deg": (0.0, 13.5), "rotation_deg": (3.5, 83.0)}
#: axial displacement of the distal fragment drawn from this range (mm, + proximal)
Z_RANGE_MM = (-5.0, 15.0)
#: the full cross-section sits this far beyond the highest point of the fracture surface
FULL_SECTION_OFFSET_MM = 0.5
#: shortest visible fragment in the paper's scans (mm)
MIN_VISIBLE_MM = 42.0
NAMES = ("proximal", "distal")


def cut(mesh: trimesh.Trimesh, point, normal) -> trimesh.Trimesh:
    """The part of a closed mesh on the ``+normal`` side of a plane, capped closed."""
    out = trimesh.intersections.slice_mesh_plane(
        mesh, plane_normal=np.asarray(normal, float), plane_origin=np.asarray(point, float),
        cap=True)
    if out is None or len(out.faces) == 0 or not out.is_watertight:
        raise KneenavError("cutting the bone left no closed piece: the cut plane misses the "
                           "bone or the mesh is not closed")
    return out


#: where a field-of-view edge cuts a section trimesh cannot cap closed (measured: the
#: femoral neck and greater trochanter of MC22 right, at 0.05-0.2 mm but not 0.5 mm away),
#: the edge moves by up to this (mm); the visible lengths are measured after the cut
FOV_NUDGE_MM = (0.5, -0.5, 1.0, -1.0)


def _fov_cut(mesh: trimesh.Trimesh, z: float, keep: float) -> trimesh.Trimesh:
    """The part of a fragment a scan edge at height ``z`` keeps (``keep`` +1: above)."""
    for dz in (0.0, *FOV_NUDGE_MM):
        try:
            return cut(mesh, [0.0, 0.0, z + dz], [0.0, 0.0, keep])
        except KneenavError as exc:
            failure = exc
    raise failure


@dataclass(frozen=True, eq=False)
class FractureCase:
    """A simulated fracture: the pieces (in the femur's mesh coordinates) and the truth."""

    proximal: trimesh.Trimesh
    distal: trimesh.Trimesh
    comminution: tuple
    side: str
    truth: dict = field(default_factory=dict)

    @property
    def malalignment(self) -> Malalignment:
        return Malalignment.from_dict(self.truth)

    def save(self, out_dir, fmt: str = "ply") -> Path:
        """Write proximal/distal/comminution_<i> meshes (``ply`` or ``stl``) and truth.json."""
        if fmt not in ("ply", "stl"):
            raise KneenavError(f"mesh format must be 'ply' or 'stl', got {fmt!r}")
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        self.proximal.export(out / f"proximal.{fmt}")
        self.distal.export(out / f"distal.{fmt}")
        for i, m in enumerate(self.comminution):
            m.export(out / f"comminution_{i}.{fmt}")
        write_json_atomic(out / "truth.json", self.truth)
        return out

    def save_labels(self, out_dir, voxel_mm: float = 0.8) -> Path:
        """Write the pieces as one label volume, ``labels.nii.gz`` (``voxel_mm`` voxels,
        axis-aligned, the meshes' coordinates as LPS mm): proximal 1, distal 2, the
        comminution pieces 3, 4, ... (:data:`kneenav.fracture.labels.DEFAULT_LABELS`)."""
        from ..volume import write_volume
        from .labels import voxelize

        pieces = [self.proximal, self.distal, *self.comminution]
        vol = voxelize(pieces, list(range(1, len(pieces) + 1)), voxel_mm)
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        return write_volume(vol, out / "labels.nii.gz")


def load_case(directory) -> tuple[trimesh.Trimesh, trimesh.Trimesh, list, dict]:
    """Read a saved case: (proximal, distal, [comminution pieces], truth)."""
    from ..io import read_mesh

    d = Path(directory)

    def one(stem):
        for ext in ("ply", "stl", "obj"):
            if (d / f"{stem}.{ext}").exists():
                return read_mesh(d / f"{stem}.{ext}")
        raise KneenavError(f"{d}: no {stem}.ply/.stl/.obj; is it a simulated case directory?")

    comm = [read_mesh(p) for p in sorted(d.glob("comminution_*.*"))]
    truth_p = d / "truth.json"
    truth = json.loads(truth_p.read_text()) if truth_p.exists() else {}
    return one("proximal"), one("distal"), comm, truth


def draw_malalignment(rng: np.random.Generator) -> Malalignment:
    """Signed DOF with magnitudes uniform in Table I's ranges, axial shift in Z_RANGE_MM."""
    v = {k: float(rng.uniform(*r) * rng.choice([-1.0, 1.0])) for k, r in TABLE_I.items()}
    return Malalignment(z_mm=float(rng.uniform(*Z_RANGE_MM)), **v)


def _transformed(mesh: trimesh.Trimesh, T) -> trimesh.Trimesh:
    m = mesh.copy()
    m.apply_transform(T)
    return m


def _translation(t) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


#: split planes drawn per comminution split before giving up
SPLIT_TRIES = 10


def _split(piece: trimesh.Trimesh, n: int, rng) -> list:
    """Split a closed piece into n closed pieces by planes through its interior; a plane
    whose cut trimesh cannot cap closed is drawn again (measured: study seed 1, S03
    configuration 2, a non-manifold cap with one install's triangulation libraries)."""
    pieces = [piece]
    for _ in range(n - 1):
        big = max(range(len(pieces)), key=lambda i: pieces[i].volume)
        p = pieces.pop(big)
        for _ in range(SPLIT_TRIES):
            c = p.center_mass + rng.normal(scale=1.0, size=3)
            nrm = rng.normal(size=3)
            nrm /= np.linalg.norm(nrm)
            try:
                halves = [cut(p, c, nrm), cut(p, c, -nrm)]
                break
            except KneenavError as exc:
                failure = exc
        else:
            raise failure
        pieces += halves
    return pieces


def _scatter(piece, centre_xy, rng) -> np.ndarray:
    """A displacement moving a comminution piece outward from the shaft, turned a little."""
    c = piece.center_mass
    out = np.r_[c[:2] - centre_xy, 0.0]
    out = out / np.linalg.norm(out) if np.linalg.norm(out) > 1e-6 else np.r_[
        np.cos(a := rng.uniform(0, 2 * np.pi)), np.sin(a), 0.0]
    T = rotation_about_axis(rng.normal(size=3), rng.uniform(-15, 15), c)
    T[:3, 3] += out * rng.uniform(20.0, 35.0) + rng.normal(scale=2.0, size=3)
    return T


def simulate_fracture(
    femur: Surface,
    landmarks: FemurLandmarks,
    rng: np.random.Generator,
    *,
    gap_mm: float | None = None,
    oblique_deg: float | None = None,
    comminution_pieces: int = 1,
    fov_mm: float | None = None,
    malalignment: Malalignment | None = None,
    max_tries: int = 50,
) -> FractureCase:
    """A virtual comminuted shaft fracture of an intact femur with its ground truth.

    ``gap_mm`` (the removed length along the shaft, the true leg length) is drawn from
    ``GAP_RANGE_MM`` when None; ``oblique_deg`` tilts both cut planes (0 = transverse;
    drawn in 0-30 deg when None); ``comminution_pieces`` 1-3; ``fov_mm`` crops each
    fragment to a scan of that length around the fracture (e.g. 305); ``malalignment``
    drawn from Table I when None. Poses that make pieces interpenetrate are redrawn.
    """
    if not isinstance(femur, Surface):
        raise KneenavError("simulate_fracture needs the intact femur as a kneenav Surface")
    whole = femur.mesh.copy()
    if not whole.is_watertight:  # a zero-area sliver dropped on loading leaves a null hole
        whole.fill_holes()
    if not whole.is_watertight:
        raise KneenavError(f"{femur.name}: the intact femur must be a closed mesh to be cut")
    if comminution_pieces not in (1, 2, 3):
        raise KneenavError(f"comminution_pieces must be 1, 2 or 3, got {comminution_pieces}")
    if gap_mm is not None and not (GAP_RANGE_MM[0] <= gap_mm <= GAP_RANGE_MM[1]):
        raise KneenavError(f"gap_mm must lie in the paper's range {GAP_RANGE_MM}, got {gap_mm}")
    if oblique_deg is not None and not (0.0 <= oblique_deg <= 45.0):
        raise KneenavError(f"oblique_deg must lie in [0, 45], got {oblique_deg}")
    if fov_mm is not None and fov_mm < 2 * MIN_VISIBLE_MM + GAP_RANGE_MM[1]:
        raise KneenavError(f"fov_mm={fov_mm} is too short to show both fragments")
    side = landmarks.side
    F = fracture_frame(landmarks)  # frame -> mesh
    Fi = invert(F)
    whole = _transformed(whole, Fi)  # work in frame coordinates
    intact = Surface.from_mesh(whole, check_units=False)
    z_lo, z_hi = whole.vertices[:, 2].min(), whole.vertices[:, 2].max()
    length = z_hi - z_lo
    g = float(gap_mm if gap_mm is not None else rng.uniform(*GAP_RANGE_MM))
    theta = float(oblique_deg if oblique_deg is not None else rng.uniform(0.0, 30.0))
    psi = rng.uniform(0, 2 * np.pi)
    n = np.array([np.sin(np.radians(theta)) * np.cos(psi),
                  np.sin(np.radians(theta)) * np.sin(psi), np.cos(np.radians(theta))])
    # the cut's centre along the diaphysis, far enough from the metaphyses
    zc = z_lo + length * rng.uniform(0.42, 0.58)
    axis_c = section_centroid(whole, [0, 0, zc], [0, 0, 1])
    up, lo = axis_c + [0, 0, g / 2], axis_c - [0, 0, g / 2]
    proximal = cut(whole, up, n)
    distal0 = cut(whole, lo, -n)
    segment = cut(cut(whole, lo, n), up, -n)

    mask = fracture_faces(proximal, intact)
    h = full_section_level(proximal.vertices[:, 2], proximal.faces, mask, "distal")
    origin = section_centroid(proximal, [0, 0, h + FULL_SECTION_OFFSET_MM], [0, 0, 1])

    comm0 = _split(segment, comminution_pieces, rng)
    for _ in range(max_tries):
        m = malalignment if malalignment is not None else draw_malalignment(rng)
        D_o = displacement(m, side)  # about the case origin
        D = recentre(D_o, -origin)  # the same motion in frame coordinates
        distal = _transformed(distal0, D)
        if overlaps(proximal, distal):
            if malalignment is not None:
                raise KneenavError("the given malalignment makes the fragments interpenetrate")
            continue
        comm, ok = [], True
        for piece in comm0:
            for _ in range(20):
                p = _transformed(piece, _scatter(piece, axis_c[:2], rng))
                if not any(overlaps(p, q) for q in [proximal, distal, *comm]):
                    comm.append(p)
                    break
            else:
                ok = False
                break
        if ok:
            break
    else:
        raise KneenavError(f"no interpenetration-free pose found in {max_tries} tries; "
                           "give a smaller malalignment or gap")

    visible = {}
    fov_window = None
    if fov_mm is not None:
        half = fov_mm / 2
        centre = 0.5 * (up[2] + lo[2])
        slack = half - MIN_VISIBLE_MM - g / 2 - 15.0
        centre += rng.uniform(-max(slack, 0.0), max(slack, 0.0))
        fov_window = (centre - half, centre + half)
        proximal = _fov_cut(proximal, fov_window[1], -1.0) \
            if proximal.vertices[:, 2].max() > fov_window[1] else proximal
        distal = _fov_cut(distal, fov_window[0], 1.0) \
            if distal.vertices[:, 2].min() < fov_window[0] else distal
    for name, piece in zip(NAMES, (proximal, distal), strict=True):
        visible[name] = float(np.ptp(piece.vertices[:, 2]))
    if min(visible.values()) < MIN_VISIBLE_MM:
        raise KneenavError(f"a fragment shows only {min(visible.values()):.0f} mm; "
                           "widen fov_mm")

    m_true = decompose(recentre(D, origin), side)
    truth = {
        **m_true.as_dict(),
        "leg_length_mm": g,
        "gap_mm": g,
        "oblique_deg": theta,
        "side": side,
        "comminution_pieces": len(comm),
        "origin": (F[:3, :3] @ origin + F[:3, 3]).tolist(),
        "frame_to_mesh": (F @ _translation(origin)).tolist(),
        "distal_displacement_mesh": (F @ D @ Fi).tolist(),
        "visible_length_mm": visible,
        "shortest_visible_mm": min(visible.values()),
        "fov_mm": fov_mm,
        "femur": femur.name,
    }
    back = [_transformed(p, F) for p in (proximal, distal, *comm)]
    return FractureCase(back[0], back[1], tuple(back[2:]), side, truth)
