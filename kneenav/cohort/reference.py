"""Coarse geometric landmarks for a whole femur mesh: a fallback and a test fixture.

:func:`kneenav.anatomy.detect_landmarks` is the library's landmark detector. This module
places the same landmarks with a few robust, deliberately simple rules so that the
studies and their tests can run on any whole-femur mesh even where that detector is not
installed. The rules (all in millimetres):

* long axis: first principal axis of the vertices; the proximal end is the one whose
  last 20 mm is best fitted by a sphere (the femoral head);
* hip centre: least-squares sphere through the head cap, refined twice on the vertices
  within 1.1 head radii of the centre that lie above the head's equator minus 0.5 radius;
* medial-lateral: first principal axis of the distal 30 mm slice in the transverse plane;
  medial is the side the head lies on, relative to the mid-shaft centroid;
* anterior: completes the right-handed frame (``x = y x z`` toward the patient's right);
* knee centre: the most distal surface point hit by a ray cast proximally along the
  mechanical axis through the centre of the distal slice's ML extent and AP midline
  (the roof of the intercondylar notch region);
* intercondylar notch: same ray moved 10 mm posterior (or 7, 13, 5, 16 mm, the first
  that hits within 35 mm of the knee centre); trochlear groove: the most posterior
  (deepest) anterior-surface point within +-12 mm of the ML centre, 25 mm above the most
  distal point;
* epicondyles: most medial / lateral vertex of the distal 15-45 mm band; posterior
  condyles: most posterior vertex of each half of the distal 40 mm;
* anatomic axis: line fitted through the cross-section centroids between 30 % and 70 %
  of the length from the knee;
* ML width / AP depth: extents of the distal 40 mm along the frame's x and y.

The results agree with careful manual placement to a few millimetres / degrees on the
shared femurs: good enough as self-consistent ground truth, not as clinical landmarks.
"""

from __future__ import annotations

import numpy as np
import trimesh

from ..anatomy.landmarks import FemurLandmarks
from ..errors import KneenavError
from ..surface import Surface

__all__ = ["reference_landmarks", "fit_sphere"]


def fit_sphere(P: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Algebraic least-squares sphere through N x 3 points: (centre mm, radius mm, RMS mm)."""
    A = np.c_[2 * P, np.ones(len(P))]
    b = (P**2).sum(axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:3]
    r = float(np.sqrt(max(sol[3] + c @ c, 1e-12)))
    res = float(np.sqrt(np.mean((np.linalg.norm(P - c, axis=1) - r) ** 2)))
    return c, r, res


def _ray_first_hit(mesh: trimesh.Trimesh, origin, direction) -> np.ndarray | None:
    loc, _, _ = mesh.ray.intersects_location(
        np.asarray([origin], float), np.asarray([direction], float), multiple_hits=True
    )
    if len(loc) == 0:
        return None
    d = (loc - origin) @ direction
    return loc[int(np.argmin(d))]


def reference_landmarks(surface: Surface, side: str) -> FemurLandmarks:
    """Coarse landmarks of a whole femur (see the module docstring for every rule)."""
    if side not in ("left", "right"):
        raise KneenavError("reference_landmarks needs side='left' or 'right'")
    V = surface.vertices
    c0 = V.mean(axis=0)
    _, _, Vt = np.linalg.svd(V - c0, full_matrices=False)
    axis = Vt[0]
    s = (V - c0) @ axis
    fits = []
    for sign in (1.0, -1.0):
        t = sign * s
        cap = V[t > t.max() - 20.0]
        fits.append(fit_sphere(cap)[2] / max(fit_sphere(cap)[1], 1e-9))
    if fits[1] < fits[0]:
        axis = -axis
    s = (V - c0) @ axis
    length = float(s.max() - s.min())
    # hip centre
    cap = V[s > s.max() - 20.0]
    c, r, _ = fit_sphere(cap)
    for _ in range(3):
        d = np.linalg.norm(V - c, axis=1)
        sel = (d < 1.1 * r) & ((V - c) @ axis > -0.5 * r)
        c, r, _ = fit_sphere(V[sel])
    hip = c
    # provisional distal slice and mechanical axis
    dist = s - s.min()
    distal = V[dist < 30.0]
    z = hip - distal.mean(axis=0)
    z /= np.linalg.norm(z)
    # ML direction from the distal slice
    Q = distal - distal.mean(axis=0)
    Q -= np.outer(Q @ z, z)
    _, _, Wt = np.linalg.svd(Q, full_matrices=False)
    ml = Wt[0] - (Wt[0] @ z) * z
    ml /= np.linalg.norm(ml)
    mid = V[np.abs(dist - 0.5 * length) < 10.0].mean(axis=0)
    if (hip - mid) @ ml > 0:  # the head lies medial: make ml point lateral
        ml = -ml
    lateral = ml
    right = lateral if side == "right" else -lateral
    y = np.cross(z, right)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    # frame-local coordinates about the distal slice centre
    h = (V - distal.mean(axis=0)) @ z
    h0 = h.min()
    ux, uy = V @ x, V @ y
    band = (h - h0) < 40.0
    xc = 0.5 * (ux[band].min() + ux[band].max())
    yc = 0.5 * (uy[band].min() + uy[band].max())
    base = distal.mean(axis=0)
    base = base + (xc - base @ x) * x + (yc - base @ y) * y
    mesh = surface.mesh
    start = base + (h0 - (base - distal.mean(axis=0)) @ z - 50.0) * z
    knee = _ray_first_hit(mesh, start, z)
    notch = None
    for off in (10.0, 7.0, 13.0, 5.0, 16.0):
        hit = _ray_first_hit(mesh, start - off * y, z)
        if hit is not None and knee is not None and 0.0 <= (hit - knee) @ z < 35.0:
            notch = hit
            break
    if knee is None or notch is None:
        raise KneenavError("reference_landmarks: could not find the distal surface")
    lvl = (h - h0 > 20.0) & (h - h0 < 30.0) & (np.abs(ux - xc) < 12.0) & (uy > yc)
    if not lvl.any():
        raise KneenavError("reference_landmarks: could not find the trochlear groove")
    groove = V[lvl][int(np.argmin(uy[lvl]))]
    b2 = ((h - h0) > 15.0) & ((h - h0) < 45.0)
    lat_u = V @ lateral
    med_epi = V[b2][int(np.argmin(lat_u[b2]))]
    lat_epi = V[b2][int(np.argmax(lat_u[b2]))]
    b3 = (h - h0) < 40.0
    lat_half = b3 & (lat_u > lateral @ base)
    med_half = b3 & (lat_u <= lateral @ base)
    med_pc = V[med_half][int(np.argmin(uy[med_half]))]
    lat_pc = V[lat_half][int(np.argmin(uy[lat_half]))]
    # anatomic axis through shaft centroids
    cents = []
    for f in np.linspace(0.3, 0.7, 9):
        sl = np.abs(dist - f * length) < 4.0
        if sl.sum() > 10:
            cents.append(V[sl].mean(axis=0))
    C = np.array(cents)
    cc = C.mean(axis=0)
    _, _, At = np.linalg.svd(C - cc, full_matrices=False)
    adir = At[0] if At[0] @ z > 0 else -At[0]
    return FemurLandmarks(
        side=side,
        hip_center=hip,
        knee_center=knee,
        medial_epicondyle=med_epi,
        lateral_epicondyle=lat_epi,
        medial_posterior_condyle=med_pc,
        lateral_posterior_condyle=lat_pc,
        trochlear_groove=groove,
        intercondylar_notch=notch,
        anatomic_axis_point=cc,
        anatomic_axis_direction=adir,
        ml_width_mm=float(np.ptp(ux[band])),
        ap_depth_mm=float(np.ptp(uy[band])),
        info={"source": "kneenav.cohort.reference (coarse)", "head_radius_mm": float(r)},
    )
