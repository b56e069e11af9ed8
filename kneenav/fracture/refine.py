"""The chosen fit refined on the whole bone surface, so the answer is the mesh's, not a draw's.

The multi-start and the candidates' fits work on a few hundred spread samples per piece:
enough to find the basin, but against another person's atlas the fit is a balance of
systematic residuals, and another draw of samples moved it by up to 0.6 mm / 0.3 deg. Here
the chosen proximal 9-DOF fit and the distal rigid fit are repeated, from where they ended,
on every face centre of each piece's bone surface weighted by its area (the surface
integral of the squared closest-point distance, midpoint rule): a function of the meshes
alone, the same whatever samples found the basin, provided the atlas region it is fitted to
does not hold it (30 mm around the sampled fit; a refit that slides to within 10 mm of that
region's edge, a piece of shaft whose place along the shaft nothing fixes, raises).
Their point-to-plane steps follow the closest-point directions (``normals="closest"``):
with face normals such a refit of ~29,000 face centres to an MRI atlas crept for 269
iterations (each plane step raised the RMS), and 23 study runs stopped at a 100-step cap;
with them it converges in ~10. A proximal piece of shaft (no femoral head to fix its place)
is refitted again from 5 and 10 mm either way along the shaft, the lowest converged RMS
kept: along a shaft that twists, its refit had settled ~1 deg about the shaft from a better
fit.
"""

from __future__ import annotations

import numpy as np
import trimesh

from ..errors import KneenavError
from ..registration import icp
from ..registration.damped import DAMPED_RIGID
from ..registration.scaled import ScaledRigidModel, axis_scales
from ..surface import Surface
from ..transforms import apply, from_rotation_translation, invert
from .align import FIT_NORMALS, crop, face_samples, settled
from .frame import end_fracture_faces, full_section_level, section_area, section_centroid
from .simulate import FULL_SECTION_OFFSET_MM

__all__ = ["into_frame", "refine", "moved", "scale_matrix", "within_scale_range",
           "AXIAL_RESTARTS_MM", "DISTAL_MARGIN_MM", "SCALE_RANGE"]

#: plausible scales of an atlas fitted to another adult femur (about +-2.5 SD of size)
SCALE_RANGE = (0.8, 1.25)
#: the distal fragment may use this much atlas above the proximal fracture (mm)
DISTAL_MARGIN_MM = 50.0


#: the refits stop when the area-weighted RMS falls by less than this fraction in a step
TOLERANCE = 1e-9
#: ... or after this many steps (a fit still creeping then is reported as not converged,
#: after ``align.settled``'s extra steps for a composable fit)
MAX_ITERATIONS = 100


#: the proximal refit uses the atlas this far (mm) above and below the fragment's bone
#: surface in the sampled fit's pose ...
REFIT_MARGIN_MM = 30.0
#: ... and is not trusted when it ends closer than this to that region's edge (mm)
EDGE_MM = 10.0
#: a proximal piece of shaft's refit (no femoral head to fix its place) is also restarted
#: this far (mm) along the atlas's shaft from where it settled, the lowest converged RMS
#: kept: the shaft twists along its length, so a refit settles in a valley a few mm and ~1
#: deg from a better one (seed 0's MC22_r c1 against the mirrored MC22_l: 1.0 deg off the
#: intact femurs' own fit, 0.009 mm RMS above it; issue #10's contralateral target missed
#: by 5 of 30 cases)
AXIAL_RESTARTS_MM = (-10.0, -5.0, 5.0, 10.0)


def within_scale_range(s) -> bool:
    """Whether an atlas fit's three scales are plausible for another adult femur."""
    return bool(SCALE_RANGE[0] <= np.min(s) and np.max(s) <= SCALE_RANGE[1])


def moved(mesh: trimesh.Trimesh, T) -> trimesh.Trimesh:
    m = mesh.copy()
    m.apply_transform(T)  # trimesh flips the winding of a reflection
    return m


def scale_matrix(s) -> np.ndarray:
    S = np.eye(4)
    S[:3, :3] = np.diag(s)
    return S


def into_frame(prox, dist, A: Surface, T9: np.ndarray, s: np.ndarray,
               near_planar) -> dict:
    """Step 2: the pieces rigidly into the atlas frame (patient mm), the atlas scaled to the
    patient, and the proximal fragment's fracture faces, full section and origin there."""
    to_w = scale_matrix(1.0 / s) @ T9  # rigid: input (mirrored) -> frame, patient mm
    A_w = A.transformed(scale_matrix(1.0 / s))
    prox_w, dist_w = moved(prox, to_w), moved(dist, to_w)
    mask_p = end_fracture_faces(prox_w, A_w, "distal", near_planar=near_planar)
    h_p = full_section_level(prox_w.vertices[:, 2], prox_w.faces, mask_p, "distal")
    level_p = h_p + FULL_SECTION_OFFSET_MM
    return {"to_w": to_w, "A_w": A_w, "prox_w": prox_w, "dist_w": dist_w, "mask_p": mask_p,
            "h_p": h_p, "level_p": level_p,
            "origin": section_centroid(prox_w, [0, 0, level_p], [0, 0, 1]),
            "area_p": section_area(prox_w, [0, 0, level_p], [0, 0, 1])}


def refine(b: dict, prox, dist, A: Surface, near_planar, head: bool = True) -> dict:
    """The chosen candidate ``b`` (see ``malalignment._fit``) with both fits repeated on
    the area-weighted face centres of the bone surfaces, and step 2 redone from them.
    Each fit starts where the sampled one ended; its convergence replaces the sampled
    one's in the verdict. Without the femoral head in view (``head=False``) the proximal
    refit, once converged, is also restarted :data:`AXIAL_RESTARTS_MM` (atlas mm) along the
    shaft from where it settled; a restart that converges inside the region at plausible
    scales with a lower RMS replaces it.
    A refit whose scales leave :data:`SCALE_RANGE` raises."""
    model = b["model"]
    bone = ~end_fracture_faces(prox, A, "distal", b["T9"], near_planar=near_planar)
    X, w = face_samples(prox, bone)
    # the atlas around the sampled fit's pose of the whole bone surface, wider than the
    # sampled fits' crop (10 mm around the screening pose): that crop's edge held the
    # refit, and moved with the samples (0.18 mm / 0.18 deg between two draws)
    z0 = apply(b["T9"], X)[:, 2]
    lo, hi = z0.min() - REFIT_MARGIN_MM, z0.max() + REFIT_MARGIN_MM
    A_prox = crop(A, lo, hi, "atlas (proximal part)")
    start = scale_matrix(1.0 / b["s"]) @ b["T9"]  # the sampled fit's rigid part
    # started at the sampled fit itself, composed with its rigid part as before
    model = ScaledRigidModel(model.free_axes, about=start)

    def fit(init):
        res = icp(X, A_prox, init=init, model=model, weights=w,
                  max_iterations=MAX_ITERATIONS, tolerance=TOLERANCE, normals=FIT_NORMALS)
        # composed about ``start`` whatever it starts from: a continuation is the same fit
        return settled(res, X, A_prox, model, weights=w)

    a_lo, a_hi = A.bounds[0, 2], A.bounds[1, 2]  # the atlas's own ends are no crop edge

    def slid(res) -> bool:
        z = apply(res.transform, X)[:, 2]
        return bool((lo > a_lo and z.min() < lo + EDGE_MM)
                    or (hi < a_hi and z.max() > hi - EDGE_MM))

    res9 = fit(b["T9"])
    settled_at = res9.transform
    # a creeping refit is rejected anyway (its restarts would creep as long): not polished
    for dz in () if head or not res9.converged else AXIAL_RESTARTS_MM:
        try:
            other = fit(from_rotation_translation(np.eye(3), (0.0, 0.0, dz)) @ settled_at)
        except KneenavError:  # a degenerate restart is no rival
            continue
        # a rival converged inside the region, at plausible scales, with a lower RMS (a tie
        # keeps the first): a restart that slid or left the scales does not reject the fit
        if (other.converged and other.rms < res9.rms - 1e-6 and not slid(other)
                and within_scale_range(axis_scales(other.transform, start))):
            res9 = other
    if slid(res9):
        raise KneenavError("the proximal fragment's refit slid to the edge of the atlas region "
                           f"around its sampled fit (within {EDGE_MM:g} mm): its place along "
                           "the shaft is not determined")
    s = axis_scales(res9.transform, start)
    if not within_scale_range(s):  # checked on the pose that is kept
        raise KneenavError("the atlas could not be scaled to the proximal fragment's whole "
                           f"surface within {SCALE_RANGE}")
    f = into_frame(prox, dist, A, res9.transform, s, near_planar)
    # the sampled distal fit, carried into the refined frame (input -> atlas frame)
    init = b["Td"] @ b["to_w"] @ invert(f["to_w"])
    A_dist = crop(f["A_w"], -np.inf, f["h_p"] + DISTAL_MARGIN_MM, "atlas (distal part)")
    bone_d = ~end_fracture_faces(f["dist_w"], f["A_w"], "proximal", init,
                                 near_planar=near_planar)
    Xd, wd = face_samples(f["dist_w"], bone_d)
    res_d = settled(icp(Xd, A_dist, init=init, model=DAMPED_RIGID, weights=wd,
                        max_iterations=MAX_ITERATIONS, tolerance=TOLERANCE,
                        normals=FIT_NORMALS), Xd, A_dist, DAMPED_RIGID, weights=wd)
    return {**b, **f, "res9": res9, "res_d": res_d, "s": s, "T9": res9.transform,
            "Td": res_d.transform}
