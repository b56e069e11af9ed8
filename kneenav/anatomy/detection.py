"""Automatic detection of femoral landmarks on a whole-femur mesh in any pose.

Every step is defined from the anatomy, never from the mesh's coordinate axes, so the
result moves with the bone (rigid equivariance) and a mirrored left femur gives the
mirrored landmarks of the right one. Definitions, in order:

1. **Long axis and shaft.** Principal axis of inertia of the (closed) bone; then the
   shaft axis: a least-squares line through the area centroids of 15 cross-sections of the
   diaphysis (30-70 % of the bone length, re-sliced once perpendicular to the first fit).
2. **Proximal end.** The distal end is the bulkier one: the summed cross-section area 3 %
   and 6 % of the length from each end is 1.5-1.8x larger through the condyles than
   through the femoral head (``info['end_section_area_ratio']``). The *anatomic axis*
   is then refitted the same way on the distal half of the diaphysis (15-50 % of the
   length from the distal end: the axis an intramedullary rod follows in knee
   arthroplasty); ``anatomic_axis_point`` is the mean of those centroids.
3. **Femoral head** (segmentation and fit). Seed: the proximal-cap vertex farthest from the
   shaft axis (the medial head surface), centre seeded 22 mm inside it along the radial
   direction. Then repeatedly keep the proximal vertices whose distance to the current
   centre is within a tolerance of the current radius *and* whose smoothed outward normal
   points away from the centre (cosine > 0.85): the neck (normals perpendicular to the
   neck axis), trochanters and fossa fail that test. The kept cap is fitted with a robust
   (soft-L1) geometric sphere fit; ``info`` reports ``head_radius_mm``,
   ``head_fit_rms_mm`` and ``head_fit_points``. The hip centre is the sphere centre.
4. **Anterior.** Transverse sections 8-40 mm above the distal end show, on the posterior
   side, the deep intercondylar notch between the condyles and, on the anterior side, only
   the shallow trochlear groove. The side with the deeper central dip is posterior.
5. **Medial** is the side of the shaft axis the femoral head lies on. Laterality is the
   handedness of (medial, anterior, proximal): on a right femur medial points to the
   patient's left, i.e. medial . (anterior x proximal) < 0.
6. **Distal frame.** Mechanical direction z = hip centre -> distal centre; ML direction
   from the posterior condylar line (two refinements), then from the epicondyles.
   *Epicondyles*: the most medial / lateral points of the distal femur (up to 45 mm above
   its distal end) along that ML direction. *Posterior condyles*: the most posterior points
   of the medial and lateral halves (split at the epicondyle midpoint).
7. **Trochlear groove and notch** (Whiteside's AP axis) on the transverse section through
   the epicondyle midpoint (the classic CT slice): the trochlear groove is the deepest
   (most posterior) point of the anterior outline between the two facet crests; the
   intercondylar notch is the deepest (most anterior) point of the posterior outline
   between the condyles. If that section is above the trochlea or the notch, the next
   section 2 mm more distal is used, down to the distal end.
8. **Knee centre**: the point where the line from the hip centre through the epicondyle
   midpoint (the ISB knee centre) leaves the distal surface of the femur -- i.e. the
   mechanical axis's distal intersection with the bone, between the condyles at the top
   of the intercondylar notch / distal trochlea. Only intersections with the distal femur
   count. When the line runs through the notch without touching bone or only grazes the
   posterior surface above it (it passes just behind the notch roof), the knee centre is
   the notch-roof point: the line is moved anteriorly by the least amount (0.25 mm steps)
   that makes it run through the metaphysis (>= 12 mm of bone) and the point where it
   leaves the roof is taken
   (``info['knee_center_from']`` says which).
10. **Self-check**: the result must be a plausible adult femur
   (:mod:`kneenav.anatomy.plausibility`: mechanical axis 300-550 mm, epicondylar width
   55-110 mm, AP axis 70-110 deg to the epicondylar axis, hip and knee centres at their
   ends of the bone, posterior condyles behind the epicondyles, ...), else KneenavError.
9. **Distal dimensions** in the final anatomical frame: ``ml_width_mm`` and ``ap_depth_mm``
   are the ML and AP extents of the femur below the transverse plane 10 mm above the
   epicondyles.
"""

from __future__ import annotations

import warnings

import numpy as np
import scipy.sparse as sp
import trimesh
from scipy.optimize import least_squares
from trimesh.intersections import mesh_plane

from ..errors import KneenavError
from ..surface import Surface
from .landmarks import SIDES, FemurLandmarks
from .plausibility import DEFAULT_PLAUSIBILITY, PlausibleFemur, check_plausible

__all__ = ["detect_landmarks", "fit_sphere", "detect_side", "measurements", "MIN_FEMUR_LENGTH_MM",
           "section_area_centroid"]

#: shortest bone accepted as a whole femur (adult femora are 350-550 mm)
MIN_FEMUR_LENGTH_MM = 250.0
#: plausible femoral-head radius range (mm) for an accepted sphere fit
HEAD_RADIUS_RANGE_MM = (14.0, 35.0)
#: anatomic axis fitted between these fractions of the length from the distal end
ANATOMIC_AXIS_SPAN = (0.15, 0.5)


# --------------------------------------------------------------------------- sphere fit
def fit_sphere(points, *, robust: bool = False) -> tuple[np.ndarray, float, float]:
    """Least-squares sphere through N x 3 points (mm): ``(center, radius, rms)``.

    Algebraic (linear) fit refined by a geometric fit of the point-to-sphere distances;
    ``robust=True`` uses a soft-L1 loss (1 mm scale) so outliers weigh less. ``rms`` is
    the root-mean-square point-to-sphere distance (mm) over all points.
    """
    P = np.asarray(points, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3 or len(P) < 4 or not np.isfinite(P).all():
        raise KneenavError("fit_sphere needs at least 4 finite 3-D points (N x 3, mm)")
    mu = P.mean(axis=0)
    Q = P - mu
    A = np.c_[2 * Q, np.ones(len(Q))]
    b = (Q**2).sum(axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c0 = sol[:3]
    r0 = np.sqrt(max(sol[3] + c0 @ c0, 1e-12))

    def resid(x):
        return np.linalg.norm(Q - x[:3], axis=1) - x[3]

    res = least_squares(
        resid, np.r_[c0, r0], loss="soft_l1" if robust else "linear", f_scale=1.0,
        method="trf" if robust else "lm",
    )
    c, r = res.x[:3], abs(float(res.x[3]))
    rms = float(np.sqrt(np.mean((np.linalg.norm(Q - c, axis=1) - r) ** 2)))
    if not np.isfinite(r) or not np.isfinite(rms):
        raise KneenavError("sphere fit failed: the points do not constrain a sphere")
    return c + mu, r, rms


# --------------------------------------------------------------------------- helpers
def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def _perp(v, axis) -> np.ndarray:
    """Unit component of v perpendicular to the unit vector axis."""
    return _unit(v - np.dot(v, axis) * axis)


def _smoothed_normals(mesh: trimesh.Trimesh, iterations: int = 4) -> np.ndarray:
    """Vertex normals averaged over the 1-ring ``iterations`` times (tames MRI staircases)."""
    n = np.asarray(mesh.vertex_normals, dtype=float)
    e = mesh.edges_unique
    nv = len(mesh.vertices)
    A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                      shape=(nv, nv)).tocsr() + sp.identity(nv, format="csr")
    for _ in range(iterations):
        n = A @ n
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return n


def section_area_centroid(seg3: np.ndarray, faces: np.ndarray, normals: np.ndarray, origin, nrm):
    """Area and area centroid (3-D) of a cross-section given its segments (Green's theorem).

    Segments from different faces come unordered; each is oriented so that the bone's
    outward normal lies on its right, which makes the signed areas add up correctly.
    """
    if len(seg3) == 0:
        return 0.0, None
    u = _perp(np.array([1.0, 0.0, 0.0]) if abs(nrm[0]) < 0.9 else np.array([0.0, 1.0, 0.0]), nrm)
    v = np.cross(nrm, u)
    a, b = seg3[:, 0], seg3[:, 1]
    d = b - a
    flip = np.einsum("ij,ij->i", np.cross(d, nrm), normals[faces]) < 0
    a, b = np.where(flip[:, None], b, a), np.where(flip[:, None], a, b)
    ax, ay = (a - origin) @ u, (a - origin) @ v
    bx, by = (b - origin) @ u, (b - origin) @ v
    cr = ax * by - bx * ay
    area = 0.5 * cr.sum()
    if abs(area) < 1e-9:
        return 0.0, None
    cx = ((ax + bx) * cr).sum() / (6 * area)
    cy = ((ay + by) * cr).sum() / (6 * area)
    return float(abs(area)), np.asarray(origin) + cx * u + cy * v


def _shaft_line(
    mesh: trimesh.Trimesh, center, axis, span=(0.3, 0.7), iterations: int = 2
) -> tuple[np.ndarray, np.ndarray, list]:
    """Line fit through cross-section centroids between fractions ``span`` of the length.

    Fractions count from the end that ``-axis`` points to; the returned direction points
    along ``axis``.
    """
    d = _unit(axis)
    V = mesh.vertices
    for _ in range(iterations):
        h = (V - center) @ d
        hs = h.min() + np.ptp(h) * np.linspace(span[0], span[1], 15)
        cents = []
        for hi in hs:
            o = center + hi * d
            seg3, fi = mesh_plane(mesh, d, o, return_faces=True)
            _area, c = section_area_centroid(seg3, fi, mesh.face_normals, o, d)
            if c is not None:
                cents.append(c)
        if len(cents) < 5:
            raise KneenavError(
                "could not slice the femoral shaft: the mesh is not a closed femur surface "
                "(repair holes or give the whole bone)"
            )
        C = np.array(cents)
        mu = C.mean(axis=0)
        _, _, Vt = np.linalg.svd(C - mu)
        nd = Vt[0] if Vt[0] @ d > 0 else -Vt[0]
        center, d = mu, nd
    return center, d, cents


def _section_2d(mesh, origin, normal, ex, ey, spacing: float | None = None) -> np.ndarray:
    """Cross-section outline as dense 2-D points in the (ex, ey) in-plane basis.

    Each segment gives 5 points, or with ``spacing`` (mm) enough that no two are farther
    apart than that (long segments of coarse meshes otherwise leave profile bins empty).
    """
    seg = mesh_plane(mesh, normal, origin)
    if len(seg) == 0:
        return np.empty((0, 2))
    n = 5
    if spacing is not None:
        longest = float(np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1).max())
        n = int(np.clip(np.ceil(longest / spacing) + 1, 5, 400))
    t = np.linspace(0.0, 1.0, n)[None, :, None]
    P = (seg[:, :1] + t * (seg[:, 1:] - seg[:, :1])).reshape(-1, 3) - origin
    return np.c_[P @ ex, P @ ey]


def _profile(P2: np.ndarray, lo: float, hi: float, front: bool, step: float = 1.0):
    """Outline profile: per x-bin the largest (front) or smallest y; NaN where empty."""
    edges = np.arange(lo, hi + step, step)
    idx = np.digitize(P2[:, 0], edges) - 1
    ok = (idx >= 0) & (idx < len(edges) - 1)
    prof = np.full(len(edges) - 1, np.nan)
    if front:
        np.fmax.at(prof, idx[ok], P2[ok, 1])
    else:
        np.fmin.at(prof, idx[ok], P2[ok, 1])
    xs = 0.5 * (edges[:-1] + edges[1:])
    return xs, prof


def _dip(xs, prof, xc: float, half: float, crest: float):
    """Depth and location of the central dip of a 'front' profile (larger y = outward).

    The dip is the minimum within ``xc +- half``; its depth is measured below the lower of
    the two crests found within ``crest`` on either side. Returns (depth, x, y) or None.
    """
    inner = np.abs(xs - xc) <= half
    if not inner.any() or np.isnan(prof[inner]).any():
        return None
    # 3-bin moving average to ignore staircase steps
    sm = prof.copy()
    with warnings.catch_warnings():  # all-NaN windows (gaps in the outline) stay NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        sm[1:-1] = np.nanmean(np.c_[prof[:-2], prof[1:-1], prof[2:]], axis=1)
    ii = np.flatnonzero(inner)
    k = ii[np.argmin(sm[ii])]
    left = (xs < xs[k]) & (xs >= xc - crest)
    right = (xs > xs[k]) & (xs <= xc + crest)
    if not left.any() or not right.any():
        return None
    lmax, rmax = np.nanmax(sm[left]), np.nanmax(sm[right])
    if not (np.isfinite(lmax) and np.isfinite(rmax)):
        return None
    # sub-bin location: vertex of the parabola through the smoothed minimum and its
    # neighbours, so the dip (and Whiteside's line) is not quantised to the 1 mm bins
    x_k, y_k = float(xs[k]), float(prof[k])
    if 0 < k < len(sm) - 1 and np.isfinite(sm[k - 1 : k + 2]).all():
        a, b, c = sm[k - 1], sm[k], sm[k + 1]
        curv = a - 2.0 * b + c
        if curv > 1e-12:
            off = float(np.clip(0.5 * (a - c) / curv, -0.5, 0.5))
            x_k += off * float(xs[1] - xs[0])
    return float(min(lmax, rmax) - sm[k]), x_k, y_k


def name_of(surface: Surface) -> str:
    return surface.name


def _main_mesh(surface: Surface) -> trimesh.Trimesh:
    mesh = surface.mesh
    n_open = int(len(trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)))
    if n_open > 3 * surface.dropped_degenerate + 20:
        # dropped zero-area slivers leave a few open edges each; a cut bone has a long rim
        raise KneenavError(
            f"{name_of(surface)}: the femur surface is open ({n_open} boundary edges); landmark "
            "detection needs a closed whole-femur mesh: fill the holes first"
        )
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, len(mesh.faces))
    counts = np.bincount(labels)
    if counts.max() < 0.95 * len(mesh.faces):
        raise KneenavError(
            f"{name_of(surface)}: the mesh is broken into {len(counts)} pieces (the largest "
            f"holds {counts.max() / len(mesh.faces):.0%} of the triangles); give one whole "
            "femur surface"
        )
    return mesh


def _as_surface(surface_or_mesh) -> Surface:
    if isinstance(surface_or_mesh, Surface):
        return surface_or_mesh
    if isinstance(surface_or_mesh, trimesh.Trimesh):
        return Surface.from_mesh(surface_or_mesh)
    raise KneenavError(
        f"expected a kneenav Surface or trimesh.Trimesh, got {type(surface_or_mesh).__name__}"
    )


# --------------------------------------------------------------------------- head
def _fit_head(V, N, axis_pt, z, L, name):
    """Segment the femoral head from the proximal femur and fit a sphere (see module doc)."""
    h = (V - axis_pt) @ z
    prox = h > h.max() - 0.25 * L
    P, Np = V[prox], N[prox]
    rad = (P - axis_pt) - np.outer((P - axis_pt) @ z, z)
    rr = np.linalg.norm(rad, axis=1)
    k = int(np.argmax(rr))
    c = P[k] - 22.0 * rad[k] / rr[k]
    r, tol = 22.0, 8.0
    sel = None
    for _ in range(12):
        D = P - c
        dist = np.linalg.norm(D, axis=1)
        cosang = np.einsum("ij,ij->i", D, Np) / np.maximum(dist, 1e-9)
        new = (np.abs(dist - r) < tol) & (cosang > 0.85)
        if new.sum() < 30:
            break
        c_new, r, rms = fit_sphere(P[new], robust=True)
        moved = np.linalg.norm(c_new - c)
        c, sel = c_new, new
        tol = max(3.0 * rms, 2.0)
        if moved < 1e-3:
            break
    if sel is None or sel.sum() < 30:
        raise KneenavError(
            f"{name}: no femoral head found at the proximal end (no spherical cap of outward-"
            "facing surface); give a whole femur including the head"
        )
    c, r, rms = fit_sphere(P[sel], robust=True)
    lo, hi = HEAD_RADIUS_RANGE_MM
    if not (lo <= r <= hi) or rms > 3.0:
        raise KneenavError(
            f"{name}: no femoral head found (best sphere at the proximal end has radius "
            f"{r:.1f} mm, residual {rms:.2f} mm; a femoral head is {lo:.0f}-{hi:.0f} mm in "
            "radius); give a whole femur including the head, in millimetres"
        )
    # a real head is a cap: its points must surround the centre over a wide solid angle
    dirs = (P[sel] - c) / r
    spread = float(np.linalg.norm(dirs.mean(axis=0)))
    if spread > 0.8:
        raise KneenavError(
            f"{name}: no femoral head found (the spherical patch at the proximal end is too "
            "small to be a femoral head); give a whole femur including the head"
        )
    return c, r, rms, int(sel.sum())


# --------------------------------------------------------------------------- main
def detect_side(surface_or_mesh) -> str:
    """'left' or 'right', from the anatomy (head medial, trochlea anterior, proximal up)."""
    return detect_landmarks(surface_or_mesh).side


def detect_landmarks(
    surface_or_mesh,
    side: str | None = None,
    *,
    plausibility: PlausibleFemur = DEFAULT_PLAUSIBILITY,
) -> FemurLandmarks:
    """Detect all :class:`FemurLandmarks` on a whole femur mesh (mm) in any pose.

    ``side`` ('left'/'right') is checked against the detected laterality when given; a
    contradiction raises KneenavError (a mirrored mesh or a wrong label). The result is
    checked against ``plausibility`` (adult femur ranges) and refused with a KneenavError
    naming the bone and the failed check. See the module docstring for every definition.
    """
    if not isinstance(plausibility, PlausibleFemur):
        raise KneenavError("plausibility must be a kneenav.anatomy.plausibility.PlausibleFemur")
    if side is not None and side not in SIDES:
        raise KneenavError(f"side must be 'left', 'right' or None, got {side!r}")
    surface = _as_surface(surface_or_mesh)
    name = surface.name
    mesh = _main_mesh(surface)
    V = np.asarray(mesh.vertices, dtype=float)

    # 1. principal axes, length
    e = _unit(mesh.principal_inertia_vectors[0])
    com = np.asarray(mesh.center_mass, dtype=float)
    h = (V - com) @ e
    L = float(np.ptp(h))
    if L < MIN_FEMUR_LENGTH_MM:
        raise KneenavError(
            f"{name}: the bone is only {L:.0f} mm long; detection needs a whole adult femur "
            f"(>= {MIN_FEMUR_LENGTH_MM:.0f} mm, head to condyles) in millimetres. If this is a "
            "partial (e.g. distal) femur supply landmarks instead; if it is in cm, scale to mm"
        )
    extent_w = np.ptp(V - np.outer(h, e), axis=0).max()
    if extent_w > 0.6 * L:
        raise KneenavError(f"{name}: the shape is not elongated like a femur; give a whole femur")

    # 2. shaft axis and proximal end
    axis_pt, z, _cents = _shaft_line(mesh, com, e)
    s = (V - axis_pt) @ z
    end_area = []
    for end, sgn in ((s.min(), 1.0), (s.max(), -1.0)):
        a = 0.0
        for frac in (0.03, 0.06):
            o = axis_pt + (end + sgn * frac * L) * z
            seg, fi = mesh_plane(mesh, z, o, return_faces=True)
            a += section_area_centroid(seg, fi, mesh.face_normals, o, z)[0]
        end_area.append(a)
    if end_area[1] > end_area[0]:  # the condyles make the distal end the bulkier one
        z, s = -z, -s
        end_area = end_area[::-1]
    info: dict = {
        "length_mm": L,
        "end_section_area_ratio": float(end_area[0] / max(end_area[1], 1e-9)),
    }

    # anatomic axis proper: the distal half of the diaphysis (the IM-rod axis of TKA)
    aa_pt, aa_dir, _ = _shaft_line(mesh, axis_pt, z, span=ANATOMIC_AXIS_SPAN, iterations=1)
    if aa_dir @ z < 0:
        aa_dir = -aa_dir

    # 3. femoral head
    N = _smoothed_normals(mesh)
    hip, r_head, rms_head, n_head = _fit_head(V, N, axis_pt, z, L, name)
    info.update(head_radius_mm=float(r_head), head_fit_rms_mm=float(rms_head),
                head_fit_points=n_head)

    # 5 (part). medial direction from the head; 4. anterior from notch vs trochlea
    medial0 = _perp(hip - axis_pt, z)
    w = np.cross(z, medial0)
    s_min = float(s.min())
    evidence = 0.0
    for hgt in np.arange(8.0, 40.1, 4.0):
        o = axis_pt + (s_min + hgt) * z
        P2 = _section_2d(mesh, o, z, medial0, w)
        if len(P2) == 0:
            continue
        xc = 0.5 * (P2[:, 0].min() + P2[:, 0].max())
        half_w = 0.5 * np.ptp(P2[:, 0])
        for sign in (1.0, -1.0):
            Q = P2 * [1.0, sign]
            xs, prof = _profile(Q, xc - half_w, xc + half_w, front=True)
            dp = _dip(xs, prof, xc, 0.25 * half_w, 0.8 * half_w)
            if dp is not None:
                evidence += -sign * dp[0]  # a deep dip on side `sign` = posterior there
    if abs(evidence) < 1.0:
        raise KneenavError(
            f"{name}: could not tell anterior from posterior at the distal femur (no "
            "intercondylar notch or trochlear groove found); give a whole, undamaged femur"
        )
    anterior0 = w if evidence > 0 else -w
    info["notch_vs_trochlea_evidence_mm"] = float(abs(evidence))
    handed = float(np.dot(medial0, np.cross(anterior0, z)))
    detected = "right" if handed < 0 else "left"
    if side is not None and side != detected:
        raise KneenavError(
            f"{name}: side={side!r} was given but the anatomy is a {detected} femur (femoral "
            f"head medial, trochlea anterior); check the side label, or mirror the mesh "
            "(kneenav.anatomy.mirror) if it was reflected"
        )
    side = detected
    lat_sign = 1.0 if side == "right" else -1.0  # frame x = lat_sign * lateral

    # 6. distal frame: mechanical z, ML from posterior condyles, then epicondyles
    distal = s < s_min + 45.0
    D = V[distal]
    zc = _unit(hip - D.mean(axis=0))
    ml = _perp(-medial0, zc)  # lateral
    ap = _unit(np.cross(zc, ml) * lat_sign)
    for _ in range(3):
        ml = _perp(np.cross(ap, zc) * lat_sign, zc)  # lateral
        cen = D.mean(axis=0)
        x = (D - cen) @ ml
        y = (D - cen) @ ap
        med_pc = D[x < 0][np.argmin(y[x < 0])]
        lat_pc = D[x >= 0][np.argmin(y[x >= 0])]
        ml = _perp(lat_pc - med_pc, zc)
        ap = _unit(np.cross(zc, ml) * lat_sign)
        ap = ap if np.dot(ap, anterior0) > 0 else -ap
    x = D @ ml
    med_epi = D[np.argmin(x)]
    lat_epi = D[np.argmax(x)]
    epi_mid = 0.5 * (med_epi + lat_epi)
    zc = _unit(hip - epi_mid)
    ml = _perp(lat_epi - med_epi, zc)
    ap = _unit(np.cross(zc, ml) * lat_sign)
    ap = ap if np.dot(ap, anterior0) > 0 else -ap
    x = (D - epi_mid) @ ml
    y = (D - epi_mid) @ ap
    med_pc = D[x < 0][np.argmin(y[x < 0])]
    lat_pc = D[x >= 0][np.argmin(y[x >= 0])]

    # 7. trochlear groove and notch on transverse sections through / below the epicondyles
    zd = float(((D - epi_mid) @ zc).min())
    half_w = 0.5 * float(np.ptp(x))
    groove, notch = _groove_and_notch(surface, epi_mid, zc, ml, ap, zd, half_w, None, name)
    lo, hi = plausibility.ap_vs_epicondylar_deg
    if not lo <= _ap_vs_ml_deg(groove, notch, zc, ml) <= hi:
        # a coarse or noisy outline can leave a 1 mm profile bin without its anterior
        # (posterior) points, faking a dip; sample the sections densely and look again
        groove, notch = _groove_and_notch(surface, epi_mid, zc, ml, ap, zd, half_w, 0.2, name)

    # 8. knee centre: where hip -> epicondyle midpoint leaves the distal surface
    knee, how = _knee_center(surface, hip, zc, ap, D, name)
    info["knee_center_from"] = how

    try:
        lm = FemurLandmarks(
            side=side,
            hip_center=hip,
            knee_center=knee,
            medial_epicondyle=med_epi,
            lateral_epicondyle=lat_epi,
            medial_posterior_condyle=med_pc,
            lateral_posterior_condyle=lat_pc,
            trochlear_groove=groove,
            intercondylar_notch=notch,
            anatomic_axis_point=aa_pt,
            anatomic_axis_direction=aa_dir,
            ml_width_mm=1.0,
            ap_depth_mm=1.0,
            info=info,
        )
    except KneenavError as exc:
        raise KneenavError(f"{name}: implausible landmarks: {exc}; the detection failed on "
                           "this mesh") from None
    # 9. distal dimensions in the final frame
    Fp = lm.to_frame(V)
    ze = float(lm.to_frame(epi_mid[None])[0, 2])
    low = Fp[:, 2] < ze + 10.0
    ml_w, ap_d = float(np.ptp(Fp[low, 0])), float(np.ptp(Fp[low, 1]))
    info.update(measurements(lm))
    from dataclasses import replace

    lm = replace(lm, ml_width_mm=ml_w, ap_depth_mm=ap_d, info=info)
    check_plausible(lm, name, V, plausibility)
    return lm


def _groove_and_notch(surface, epi_mid, zc, ml, ap, zd, half_w, spacing, name):
    """Trochlear groove and intercondylar notch (module doc, step 7), snapped to the surface."""
    mesh = surface.mesh
    groove = notch = None
    for dz in np.arange(0.0, -zd, 2.0):
        o = epi_mid - dz * zc
        P2 = _section_2d(mesh, o, zc, ml, ap, spacing)
        if len(P2) == 0:
            continue
        if groove is None:
            xs, prof = _profile(P2, -half_w, half_w, front=True)
            dp = _dip(xs, prof, 0.0, 0.3 * half_w, 0.8 * half_w)
            if dp is not None and dp[0] > 1.0:
                groove = o + dp[1] * ml + dp[2] * ap
        if notch is None:
            xs, prof = _profile(P2 * [1.0, -1.0], -half_w, half_w, front=True)
            dp = _dip(xs, prof, 0.0, 0.3 * half_w, 0.8 * half_w)
            if dp is not None and dp[0] > 3.0:
                notch = o + dp[1] * ml - dp[2] * ap
        if groove is not None and notch is not None:
            break
    if groove is None or notch is None:
        missing = "trochlear groove" if groove is None else "intercondylar notch"
        raise KneenavError(f"{name}: no {missing} found on the distal femur; give a whole femur")
    # snap to the surface (sections sample the surface already; this removes bin offsets)
    groove, notch = surface.closest(np.array([groove, notch])).points
    return groove, notch


def _ap_vs_ml_deg(groove, notch, zc, ml) -> float:
    """Angle (deg) of Whiteside's line, in the transverse plane, to the ML direction."""
    a = groove - notch
    a = a - np.dot(a, zc) * zc
    n = float(np.linalg.norm(a))
    if n < 1e-9:
        return 0.0
    return float(np.degrees(np.arccos(np.clip(np.dot(a / n, ml), -1.0, 1.0))))


#: a line through the distal femur that stays this long (mm) in bone runs through the
#: metaphysis to the notch roof rather than grazing the posterior surface of the shaft
_KNEE_CHORD_MM = 12.0


def _knee_center(surface: Surface, hip, zc, ap, D, name: str):
    """Knee centre on the line hip -> epicondyle midpoint (direction -zc), on the distal femur.

    Only ray hits on the distal femur ``D`` (vertices up to 45 mm above its end) count,
    never the exit from the femoral head; the farthest of them is where the line leaves the
    distal surface. When the line runs through the intercondylar notch without touching
    bone, or only grazes the posterior surface above it (less than ``_KNEE_CHORD_MM`` in
    bone: it passes just behind the notch roof, the notch being open posteriorly), it is moved
    anteriorly (``ap``) in 0.25 mm steps until it runs through the metaphysis (at least
    ``_KNEE_CHORD_MM`` in bone) to the notch roof: where it leaves the roof is the knee
    centre. Returns (point, how).
    """
    down = -zc
    t_top, t_end = float(((D - hip) @ down).min()), float(((D - hip) @ down).max())
    for shift in np.arange(0.0, 10.01, 0.25):
        start = hip + shift * ap
        hits, _, _ = surface.mesh.ray.intersects_location([start], [down], multiple_hits=True)
        t = np.sort((hits - start) @ down) if len(hits) else np.empty(0)
        near = (t >= t_top) & (t <= t_end + 1.0)
        if not near.any():
            continue
        t_exit = float(t[near].max())
        before = t[t < t_exit - 1e-6]
        chord = t_exit - (float(before.max()) if len(before) else t_top)
        if chord >= _KNEE_CHORD_MM:
            if shift == 0.0:
                return hip + t_exit * down, "mechanical axis exit"
            return start + t_exit * down, (
                f"notch roof, {shift:.2f} mm anterior of the mechanical axis")
    raise KneenavError(
        f"{name}: the mechanical axis (hip centre -> epicondyle midpoint) does not meet the "
        "distal femur within 10 mm; the detection failed on this mesh"
    )


def measurements(lm: FemurLandmarks) -> dict:
    """Derived clinical measurements (mm, deg) of a landmark set."""
    z = lm.mechanical_axis

    def proj_angle(a, b):
        a = _perp(a, z)
        b = _perp(b, z)
        return float(np.degrees(np.arccos(np.clip(a @ b, -1, 1))))

    return {
        "mechanical_anatomic_angle_deg": lm.mechanical_anatomic_angle_deg,
        "epicondylar_width_mm": lm.epicondylar_width_mm,
        "ap_vs_epicondylar_angle_deg": proj_angle(lm.ap_axis, lm.epicondylar_axis),
        "posterior_condylar_angle_deg": proj_angle(lm.epicondylar_axis,
                                                   lm.posterior_condylar_axis),
        "mechanical_axis_length_mm": float(np.linalg.norm(lm.hip_center - lm.knee_center)),
    }
