"""The fracture frame (Crookshank et al. 2014) and planar cross-sections of bone pieces.

Frame axes, for a femur with landmarks (``fracture_frame``), right-handed on either side:

* z: the shaft (anatomic) axis, pointing proximally;
* x: the posterior condylar line projected perpendicular to z, pointing toward the
  **patient's right** (lateral on a right femur, medial on a left, as kneenav's anatomical
  frame; the clinical signs in :mod:`kneenav.fracture.decompose` use the side to restore
  their meaning);
* y = z x x: anterior.

For a case the origin moves to the centre of the most distal *full* cross-section of the
proximal fragment (:func:`full_section_level`, :func:`section_centroid`).
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from trimesh.intersections import mesh_multiplane

from ..anatomy.detection import section_area_centroid
from ..anatomy.landmarks import FemurLandmarks
from ..errors import KneenavError
from ..surface import Surface

__all__ = [
    "fracture_frame",
    "section_area",
    "section_centroid",
    "section_centroids",
    "section_moments",
    "end_fracture_faces",
    "fracture_faces",
    "full_section_level",
    "near_planar_faces",
]


def fracture_frame(landmarks: FemurLandmarks) -> np.ndarray:
    """4 x 4 fracture frame -> mesh coordinates (columns x, y, z, origin at the knee centre)."""
    z = np.asarray(landmarks.anatomic_axis_direction, float)
    x = landmarks.side_sign * landmarks.posterior_condylar_axis
    x = x - (x @ z) * z
    n = np.linalg.norm(x)
    if n < 1e-6:
        raise KneenavError("the posterior condylar line is parallel to the shaft axis: the "
                           "landmarks are broken; re-detect them")
    x /= n
    y = np.cross(z, x)
    F = np.eye(4)
    F[:3, 0], F[:3, 1], F[:3, 2], F[:3, 3] = x, y, z, landmarks.knee_center
    return F


def _as_trimesh(mesh) -> trimesh.Trimesh:
    if isinstance(mesh, Surface):
        return mesh.mesh
    if isinstance(mesh, trimesh.Trimesh):
        return mesh
    raise KneenavError(f"expected a bone mesh (trimesh or Surface), got {type(mesh).__name__}")


def _section(mesh, origin, normal):
    sec = _as_trimesh(mesh).section(plane_origin=np.asarray(origin, float),
                                     plane_normal=np.asarray(normal, float))
    if sec is None:
        return None, None
    planar, to_3d = sec.to_2D()
    return planar, to_3d


def section_moments(mesh, origin, normal, offsets=(0.0,), closed: bool | None = None) -> list:
    """``[(area mm^2, area centroid or None), ...]`` of the closed mesh's cross-sections on
    the planes ``origin + offset * normal``.

    The section's segments (trimesh's plane intersection) are oriented by their faces'
    outward normals and summed by Green's theorem
    (:func:`kneenav.anatomy.detection.section_area_centroid`) without building polygons:
    the same values as trimesh's ``Path2D`` to 1e-12 mm^2, several times faster. A mesh that is
    not closed goes through trimesh's polygons instead (its open contours have no area),
    unless ``closed=True``: the caller knows every plane cuts it where it is closed (a crop
    of a closed mesh, the planes well inside the cropped range).
    """
    m = _as_trimesh(mesh)
    n = np.asarray(normal, float)
    n = n / np.linalg.norm(n)
    o = np.asarray(origin, float)
    offsets = np.atleast_1d(np.asarray(offsets, float))
    if not (m.is_watertight if closed is None else closed):
        return [_polygon_moments(m, o + h * n, n) for h in offsets]
    out = []
    for h, seg, T, f in zip(offsets, *mesh_multiplane(m, o, n, offsets), strict=True):
        seg3 = np.asarray(seg, float).reshape(-1, 2) @ np.asarray(T)[:3, :2].T + \
            np.asarray(T)[:3, 3]  # the plane's 2-D segments back in 3-D
        area, c = section_area_centroid(seg3.reshape(-1, 2, 3), f, m.face_normals,
                                        o + h * n, n)
        out.append((area, c) if c is not None else (0.0, None))
    return out


def _polygon_moments(m, origin, normal) -> tuple:
    planar, to_3d = _section(m, origin, normal)
    if planar is None or planar.area <= 0:
        return 0.0, None
    polys = planar.polygons_full
    a = np.array([p.area for p in polys])
    c = np.array([[p.centroid.x, p.centroid.y] for p in polys])
    c2 = (a[:, None] * c).sum(0) / a.sum()
    return float(planar.area), trimesh.transform_points(np.array([[c2[0], c2[1], 0.0]]),
                                                        to_3d)[0]


def section_area(mesh, origin, normal) -> float:
    """Area (mm^2) of the mesh's planar cross-section (0 where the plane misses it)."""
    return section_moments(mesh, origin, normal)[0][0]


def section_centroid(mesh, origin, normal) -> np.ndarray:
    """Area centroid (mm, 3D) of the planar cross-section through ``origin``."""
    return section_centroids(mesh, origin, normal, (0.0,))[0]


def section_centroids(mesh, origin, normal, offsets) -> np.ndarray:
    """Area centroids (K x 3 mm) of the cross-sections ``origin + offset * normal``."""
    out = section_moments(mesh, origin, normal, offsets)
    if any(c is None for _, c in out):
        raise KneenavError("the cross-section plane misses the bone piece: no full section")
    return np.array([c for _, c in out])


#: a cut face is a coplanar patch at least this large (mm^2; a shaft section is 300-700) ...
MIN_CAP_AREA_MM2 = 150.0
#: ... whose faces lie on average this deep inside the intact bone (mm)
DEEP_MM = 3.0


def fracture_faces(mesh, reference: Surface, transform=None, *,
                   near_planar: bool | float = False, deep_mm: float = DEEP_MM,
                   across_deg: float | None = None) -> np.ndarray:
    """Faces of a piece that are its planar fracture (or cut) surfaces, not bone surface.

    A cut face is a patch of adjacent coplanar faces (trimesh facets) of at least
    ``MIN_CAP_AREA_MM2`` whose faces lie, area-weighted, more than ``DEEP_MM`` inside the
    intact ``reference`` bone (the intact femur, or the registered atlas; ``transform``
    maps the piece into the reference's coordinates): it spans the bone's interior. Flat
    terraces of a voxel-staircase surface lie on the bone surface and are not taken. The
    fracture surfaces must be planar (osteotomy cuts, or a segmentation closed by planar
    caps). ``near_planar=True`` (a marching-cubes surface of a voxel label) takes
    near-planar patches instead (:func:`near_planar_faces`; a number: their plane
    tolerance in mm, for rough fracture surfaces). ``deep_mm``: the depth rule;
    ``across_deg``: take only patches facing within this angle of the reference's z (the
    shaft). Returns a boolean face mask.
    """
    m = _as_trimesh(mesh)
    if near_planar is not False:
        tol = PLANE_TOLERANCE_MM if near_planar is True else float(near_planar)
        return near_planar_faces(m, reference, transform, tolerance_mm=tol, deep_mm=deep_mm)
    mask = np.zeros(len(m.faces), dtype=bool)
    big = [f for f, a in zip(m.facets, m.facets_area, strict=True) if a >= MIN_CAP_AREA_MM2]
    if across_deg is not None:
        R = np.eye(3) if transform is None else np.asarray(transform, float)[:3, :3]
        nz = (m.face_normals @ R.T)[:, 2] / np.linalg.norm(m.face_normals @ R.T, axis=1)
        big = [f for f in big if abs(nz[f[0]]) > np.cos(np.radians(across_deg))]
    if not big:
        return mask
    idx = np.concatenate(big)
    c = np.asarray(m.triangles_center[idx], float)
    if transform is not None:
        c = trimesh.transform_points(c, transform)
    depth = np.zeros(len(m.faces))
    depth[idx] = -reference.signed_distance(c)
    w = m.area_faces
    for f in big:
        if np.average(depth[f], weights=w[f]) > deep_mm:
            mask[f] = True
    return mask


#: the relaxed depth rule at the end of a fragment that must carry a fracture surface: a
#: patient's shaft wider than the (scaled) atlas's leaves a true cap only 1.5-2.7 mm deep on
#: average (measured), where a bone-surface terrace lies about on the surface
SHALLOW_MM = 1.0


def end_fracture_faces(mesh, reference: Surface, end: str, transform=None, *,
                       near_planar: bool | float = False) -> np.ndarray:
    """:func:`fracture_faces`, sure to find the fracture surface a fragment must have.

    ``end``: "distal" for the proximal fragment (its fracture is at its lower end),
    "proximal" for the distal fragment. Where the ``DEEP_MM`` rule finds nothing at that
    end (a patient's shaft wider than the atlas's), patches there facing along the shaft
    and lying more than ``SHALLOW_MM`` inside ``reference`` are taken instead.
    """
    m = _as_trimesh(mesh)
    mask = fracture_faces(m, reference, transform, near_planar=near_planar)
    z = m.vertices if transform is None else trimesh.transform_points(m.vertices, transform)
    half = _end_half(z[:, 2], m.faces, end)
    if (mask & half).any():
        return mask
    relaxed = fracture_faces(m, reference, transform, near_planar=near_planar,
                             deep_mm=SHALLOW_MM, across_deg=SEED_AXIS_DEG)
    return mask | (relaxed & half)


def _end_half(z_vertices: np.ndarray, faces: np.ndarray, end: str) -> np.ndarray:
    """Faces whose centre lies in the ``end`` half of the piece along z."""
    if end not in ("distal", "proximal"):
        raise KneenavError(f"end must be 'distal' or 'proximal', got {end!r}")
    mid = 0.5 * (z_vertices.min() + z_vertices.max())
    fc = z_vertices[faces].mean(axis=1)
    return (fc < mid) if end == "distal" else (fc > mid)


#: a near-planar patch: faces within this distance of its fitted plane (mm) ...
PLANE_TOLERANCE_MM = 1.0
#: ... whose normals lie within this angle of the plane's normal (deg)
PLANE_NORMAL_DEG = 45.0
#: seeds of a near-planar patch: connected faces this deep inside the reference, facing
#: within this angle of the shaft axis (deg; a shaft fracture's surface runs across the
#: shaft, the bone surface along it) ...
SEED_AXIS_DEG = 60.0
#: ... at least this large together (mm^2)
MIN_SEED_AREA_MM2 = 30.0


def _components(m: trimesh.Trimesh, sel: np.ndarray) -> np.ndarray:
    """Edge-connected components of the selected faces (-1 for the others)."""
    adj = m.face_adjacency
    a = adj[sel[adj[:, 0]] & sel[adj[:, 1]]]
    n = len(m.faces)
    g = coo_matrix((np.ones(len(a)), (a[:, 0], a[:, 1])), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    return np.where(sel, lab, -1)


def near_planar_faces(mesh, reference: Surface, transform=None, *,
                      tolerance_mm: float = PLANE_TOLERANCE_MM,
                      deep_mm: float = DEEP_MM) -> np.ndarray:
    """Fracture faces of a voxelized piece: near-planar patches spanning the bone's interior.

    A marching-cubes face of a (lightly smoothed) label is a staircase, not one coplanar
    facet. Seeds are connected faces lying more than ``DEEP_MM`` inside ``reference``
    (``transform``: piece -> reference, which lies in its fracture frame, z the shaft)
    and facing within ``SEED_AXIS_DEG`` of its z axis (a thinner patient's shaft surface
    can lie deep inside another person's atlas, but it faces sideways); a plane fitted to
    each seed (area-weighted) grows to the connected faces within ``tolerance_mm``
    of it whose normals lie within ``PLANE_NORMAL_DEG`` of its normal (fitted again,
    twice). A patch of at least ``MIN_CAP_AREA_MM2`` lying, area-weighted, deeper than
    ``DEEP_MM`` (``deep_mm``) is a fracture face.
    """
    m = _as_trimesh(mesh)
    c = np.asarray(m.triangles_center, float)
    cr = c if transform is None else trimesh.transform_points(c, transform)
    depth = -reference.signed_distance(cr)
    w, nrm = m.area_faces, m.face_normals
    nr = nrm if transform is None else nrm @ np.asarray(transform, float)[:3, :3].T
    nz = nr[:, 2] / np.maximum(np.linalg.norm(nr, axis=1), 1e-12)
    cos_n = np.cos(np.radians(PLANE_NORMAL_DEG))
    across = np.abs(nz) > np.cos(np.radians(SEED_AXIS_DEG))
    seeds = _components(m, (depth > deep_mm) & across)
    mask = np.zeros(len(m.faces), dtype=bool)
    for s in np.unique(seeds[seeds >= 0]):
        f = seeds == s
        if w[f].sum() < MIN_SEED_AREA_MM2 or mask[f].all():
            continue
        f = grow_plane(m, f, tolerance_mm, cos_n)
        if f.any() and w[f].sum() >= MIN_CAP_AREA_MM2 and np.average(
                depth[f], weights=w[f]) > deep_mm:
            mask |= f
    return mask


def grow_plane(m: trimesh.Trimesh, seed: np.ndarray, tolerance_mm: float,
               cos_normal: float) -> np.ndarray:
    """The near-planar patch grown from the ``seed`` faces: a plane fitted to them
    (area-weighted) grows to the connected faces within ``tolerance_mm`` of it whose normals
    lie within ``acos(cos_normal)`` of its normal (fitted again, twice)."""
    c, w, nrm = np.asarray(m.triangles_center, float), m.area_faces, m.face_normals
    f = seed
    for _ in range(3):
        if np.count_nonzero(f) < 3:  # no plane to fit
            break
        cen = np.average(c[f], axis=0, weights=w[f])
        n = np.linalg.svd((c[f] - cen) * np.sqrt(w[f])[:, None], full_matrices=False)[2][2]
        n = n if (nrm[f] @ n) @ w[f] >= 0 else -n
        ok = (np.abs((c - cen) @ n) < tolerance_mm) & (nrm @ n > cos_normal)
        grown = _components(m, ok)
        ids = np.unique(grown[f & ok])
        if not len(ids):
            break
        f = np.isin(grown, ids[ids >= 0])
    return f


def full_section_level(z_vertices: np.ndarray, faces: np.ndarray, mask: np.ndarray,
                       end: str) -> float:
    """Frame-z level (mm) of the piece's full cross-section next to its fracture.

    ``z_vertices`` are the piece's vertex z in the fracture frame, ``mask`` its fracture
    faces. ``end="distal"`` (proximal fragment): the fracture surface at the lower end of
    the piece, the level just above its highest point; ``end="proximal"`` (distal
    fragment): the level just below the lowest point of the fracture surface at its upper
    end. Fracture faces in the other half of the piece (a field-of-view cut) are ignored.
    """
    fz = z_vertices[faces]  # F x 3
    sel = mask & _end_half(z_vertices, faces, end)
    if not sel.any():
        raise KneenavError(f"no fracture surface found at the {end} end of the fragment: is it "
                           "the right piece (proximal/distal swapped?) and a closed mesh?")
    return float(fz[sel].max()) if end == "distal" else float(fz[sel].min())
