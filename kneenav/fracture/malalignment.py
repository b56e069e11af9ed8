"""The 6-DOF malalignment of a femoral shaft fracture from one scan, fully automatic.

Crookshank et al. (Comput Aided Surg 2014), without their manual alignment:

1. the atlas, in its fracture frame, is registered to the proximal fragment: automatic
   multi-start rigid alignment (:mod:`kneenav.fracture.align`), then 9-DOF scaled-rigid ICP
   (:class:`kneenav.registration.scaled.ScaledRigidModel`) to the atlas cropped to the
   fragment's extent, on the fragment's bone surface only (its fracture faces, found as the
   faces lying inside the registered atlas, are left out and the fit repeated); a piece of
   shaft without the femoral head has its periaxial fits re-ranked by its anterior bow
   (:mod:`kneenav.fracture.bow`), and fits whose fracture surfaces do not lie one gap
   apart pay for it;
2. the fit without its scales maps every piece into the atlas frame, and the atlas is
   scaled to the patient (patient millimetres throughout); the origin moves to the centre of
   the proximal fragment's most distal full cross-section;
3. the distal fragment is registered rigidly to the atlas's part below the fracture, with
   its own multi-start (anchored at the condyles and at the gap the comminution implies);
4. the chosen proximal and distal fits are repeated on every face of the two bone
   surfaces, weighted by area (:mod:`kneenav.fracture.refine`): the answer is the
   meshes', not one draw of samples';
5. that registration's inverse is the displacement of the distal fragment, decomposed into
   the six signed clinical DOF (:mod:`kneenav.fracture.decompose`); leg length is the
   comminution volume over the mean gap-bordering section area; after reduction the
   fragments are checked for interpenetration (python-fcl).

A left fracture is mirrored onto a right atlas (and back): the clinical signs keep their
meaning on either side. The side given is checked where the scan can tell it: the proximal
fragment with the femoral head in view, else a distal fragment showing the condyles, is
fitted as given and mirrored by the same multi-start (:mod:`kneenav.fracture.handedness`).
"""

from __future__ import annotations

import time

import numpy as np
import trimesh

from ..anatomy.mirror import reflection
from ..atlas import Atlas, load_default_atlas
from ..errors import KneenavError
from ..registration import RIGID, icp
from ..registration.damped import DAMPED_RIGID
from ..registration.scaled import ScaledRigidModel, axis_scales
from ..surface import Surface, kernel_ties
from ..transforms import apply, invert
from .align import (
    FIT_NORMALS,
    SCREEN_TRIM,
    coarse,
    crop,
    far_end_cut,
    multistart,
    reaches_end,
    sample,
    settled,
    starts,
)
from .bow import BOW_TOLERANCE_DEG, bow_checked, bow_turn_deg, diaphysis
from .collision import contact
from .decompose import DOF, TOLERANCES, decompose, recentre, side_sign
from .frame import (
    end_fracture_faces,
    fracture_frame,
    full_section_level,
    section_area,
)
from .handedness import SideCheck, other_side_rms
from .leg_length import atlas_leg_length_mm, cap_plane, leg_length_mm, mesh_volume_mm3
from .malalignment_result import MAX_SHAFT_RMS_MM, MalalignmentResult, score, verdict
from .refine import DISTAL_MARGIN_MM, SCALE_RANGE, into_frame, refine, within_scale_range
from .refine import moved as _moved
from .refine import scale_matrix as _scale
from .simulate import FULL_SECTION_OFFSET_MM

__all__ = ["MalalignmentResult", "malalignment", "MIN_FRAGMENT_MM", "score"]

#: a fit reaching this close to the atlas's top (mm) has the femoral head in view
FLUSH_MM = 10.0
#: a fragment showing less than this along its long axis cannot be registered reliably
MIN_FRAGMENT_MM = 30.0
#: the candidates' sampled fits stop at this relative RMS change when the chosen one is
#: refined on the whole surface afterwards (which decides convergence)
SAMPLED_TOLERANCE = 1e-6
#: a fit whose fracture surfaces lie this much more or less than the gap apart costs as
#: much as 1 mm^2 of closest-point RMS^2 (mm)
AXIAL_SIGMA_MM = 10.0


def _mesh(piece, name: str) -> trimesh.Trimesh:
    if isinstance(piece, Surface):
        piece = piece.mesh
    if not isinstance(piece, trimesh.Trimesh) or len(piece.faces) == 0:
        raise KneenavError(f"the {name} must be a triangle mesh (STL/PLY/OBJ), got "
                           f"{type(piece).__name__}")
    if not piece.is_watertight:
        raise KneenavError(f"the {name} mesh is not closed (watertight); segment it as a solid "
                           "piece with its fracture surface")
    if not piece.is_winding_consistent or piece.volume < 0:
        # sections, volumes and fracture faces read the winding: faces flipped by an
        # exporter made a cylinder's section 216 mm^2 instead of 314
        piece = piece.copy()
        trimesh.repair.fix_normals(piece)
    return piece


_ATLAS_CACHE: dict = {}


def _atlas_in_frame(atlas: Atlas) -> tuple[Surface, Surface]:
    """The atlas in its fracture frame, and a coarse copy for screening (cached)."""
    key = id(atlas)
    if key not in _ATLAS_CACHE:
        F = fracture_frame(atlas.require_landmarks())
        A = atlas.surface.transformed(invert(F))
        _ATLAS_CACHE.clear()
        _ATLAS_CACHE[key] = (atlas, A, coarse(A))
    return _ATLAS_CACHE[key][1:]


def _levels(z_lo: float, z_hi: float, length: float, end: str, flush_only: bool,
            step: float = 25.0) -> list:
    """Slab centres to try: flush with the bone's end (only that when the fragment reaches
    it), else also along the diaphysis."""
    L = z_hi - z_lo
    if length >= L - 1.0:
        return [0.5 * (z_lo + z_hi)]
    if flush_only:  # the epiphysis is in view; allow for a shorter patient
        flush = z_hi - length / 2 if end == "top" else z_lo + length / 2
        return [flush, flush - step if end == "top" else flush + step]
    if end == "top":
        flush = z_hi - length / 2
        lo, hi = z_lo + 0.3 * L + length / 2, flush
    else:
        flush = z_lo + length / 2
        lo, hi = flush, z_hi - 0.3 * L - length / 2
    levels = [flush] + list(np.arange(hi, lo, -step) if end == "top" else np.arange(lo, hi, step))
    return sorted(set(np.round(levels, 3)), key=lambda v: abs(v - flush))


def _translation(t) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


@kernel_ties()  # its many cropped, scaled atlas parts need no parity with libigl's ties
def malalignment(
    proximal,
    distal,
    comminution,
    side: str,
    atlas: Atlas | None = None,
    *,
    rng: np.random.Generator | None = None,
    n_points: int = 600,
    n_angles: int = 8,
    near_planar: bool | float = False,
    refined: bool = True,
) -> MalalignmentResult:
    """Measure the distal fragment's malalignment from the three pieces of one scan.

    ``proximal``, ``distal``: closed meshes (trimesh or Surface) in scan coordinates (mm);
    ``comminution``: a closed mesh or a list of them (the bone missing between the
    fragments; an empty list means none); ``side``: "left" or "right"; ``atlas``: an
    intact femur with landmarks (default: the embedded LHDL CT right femur). ``rng``
    draws the surface samples (default seed 0: deterministic). ``near_planar``: the pieces
    are marching-cubes surfaces of voxel labels, whose fracture faces are near-planar
    staircases, not planar caps (:func:`kneenav.fracture.frame.near_planar_faces`; a
    number: the patches' plane tolerance in mm, for rough fracture surfaces).
    ``refined``: the chosen fits repeated on every face of the bone surfaces, weighted by
    area (:mod:`kneenav.fracture.refine`), so the answer does not move with ``rng``'s draw.
    """
    t_start = time.perf_counter()
    timings = {}
    side_sign(side)  # refuses anything but left/right
    rng = np.random.default_rng(0) if rng is None else rng
    prox = _mesh(proximal, "proximal fragment")
    dist = _mesh(distal, "distal fragment")
    if isinstance(comminution, (trimesh.Trimesh, Surface)):
        comminution = [comminution]
    comm = [_mesh(c, f"comminution piece {i}") for i, c in enumerate(comminution)]
    atlas = load_default_atlas() if atlas is None else atlas
    if not isinstance(atlas, Atlas):
        raise KneenavError(f"atlas must be a kneenav Atlas, got {type(atlas).__name__}")
    A, A_coarse = _atlas_in_frame(atlas)
    atlas_side = atlas.require_landmarks().side
    mirrored = atlas_side != side
    M = reflection((0, 0, 0), (1, 0, 0)) if mirrored else np.eye(4)
    if mirrored:
        prox, dist, comm = _moved(prox, M), _moved(dist, M), [_moved(c, M) for c in comm]
    for name, m in (("proximal", prox), ("distal", dist)):
        length = float(np.ptp((m.vertices - m.vertices.mean(0)) @ np.linalg.svd(
            m.vertices - m.vertices.mean(0), full_matrices=False)[2][0]))
        if length < MIN_FRAGMENT_MM:
            raise KneenavError(f"the {name} fragment shows only {length:.0f} mm of bone; at "
                               f"least {MIN_FRAGMENT_MM:.0f} mm are needed to register it")
    A_pts = A.sample(4000, np.random.default_rng(1))
    z_lo, z_hi = A.bounds[:, 2]
    timings["setup_s"] = time.perf_counter() - t_start

    # 1. atlas to the proximal fragment: multi-start rigid, then 9 DOF on the bone surface
    t = time.perf_counter()
    Pp = sample(prox, n_points, rng)
    cd = dist.vertices.mean(axis=0)
    u_len = float(np.ptp((Pp - Pp.mean(0)) @ np.linalg.svd(Pp - Pp.mean(0),
                                                           full_matrices=False)[2][0]))
    head = reaches_end(Pp, cd) and not far_end_cut(prox, cd)
    # a voxel label's field-of-view cut is no planar facet: search the diaphysis too, and
    # take the femoral head as seen only when the best fit reaches the atlas's top
    unsure = head and near_planar is not False
    head = head and not unsure
    levels = _levels(z_lo, z_hi, u_len, "top", head)
    # with the femoral head in view the proximal fit is unambiguous; a piece of shaft
    # alone leaves candidates whose distal fits decide (lowest combined RMS wins)
    final_p = 1 if head else 3

    def proximal_search(P, away):  # also for the side check, on the mirrored fragment
        cand = starts(P, away, A_pts, levels, n_angles, proximal_up=True)
        timings.setdefault("proximal_starts", len(cand))  # the given fragment's
        return multistart(P[:150], P, A, cand, screen_surface=A_coarse, keep=5,
                          final=final_p)

    proximal_candidates = proximal_search(Pp, cd)
    if unsure and apply(proximal_candidates[0][0].transform, Pp)[:, 2].max() > \
            z_hi - FLUSH_MM:
        head, proximal_candidates = True, proximal_candidates[:1]
    timings["proximal_multistart_s"] = time.perf_counter() - t
    ambiguous = _ambiguous(proximal_candidates)
    side_check = None
    if head:  # the femoral head and neck tell the side: fitted mirrored as well
        t = time.perf_counter()
        side_check = SideCheck(side, "femoral head", float(proximal_candidates[0][0].rms),
                               other_side_rms(proximal_search, Pp, cd))
        timings["side_check_s"] = time.perf_counter() - t
    if not head:  # a piece of shaft: its bow, not the RMS alone, tells its periaxial angle
        proximal_candidates, _ = bow_checked(proximal_candidates, prox, Pp, A, diaphysis(A))
    best, failure, hint = None, None, {}
    for rigid, _ in proximal_candidates:
        try:
            out = _fit(rigid, prox, dist, comm, Pp, A, A_coarse, head, n_points, n_angles,
                       rng, timings, hint, near_planar, refined, side=side)
        except KneenavError as exc:
            failure = exc
            continue
        if best is None or (not out["bow_ok"], out["cost"]) < (not best["bow_ok"],
                                                               best["cost"]):
            best = out
    timings["bow_turn_deg"] = best["bow_turn"] if best is not None else None
    if best is None:
        raise failure
    t = time.perf_counter()
    if refined:
        try:
            best = refine(best, prox, dist, A, near_planar, head=head)
        except KneenavError as exc:  # the whole surface disagrees with the samples' fit
            timings["refine_failed"] = str(exc)
    timings["refine_s"] = time.perf_counter() - t
    side_check = side_check or best.get("side_check")  # the head's, else the condyles'
    t = time.perf_counter()
    b = _measure(best, atlas_side, near_planar)
    timings["measure_s"] = time.perf_counter() - t
    ambiguous = bool(ambiguous or not best["bow_ok"] or best["distal_ambiguous"])
    converged = bool(b["res9"].converged and b["res_d"].converged
                     and "refine_failed" not in timings)
    unreliable, reasons = verdict(ambiguous, converged, b["after"], b["m"].rotation_deg,
                                  (b["res9"].rms, b["res_d"].rms),
                                  timings.get("refine_failed"),
                                  # calibrated on the refit's area-weighted RMS; with
                                  # refined=False it is the sampled fit's
                                  None if head else b["res9"].rms, side_check)
    ok = {k: None if k in unreliable else abs(getattr(b["m"], k)) <= TOLERANCES[k]
          for k in DOF}
    Tc = b["Tc"]
    return MalalignmentResult(
        malalignment=b["m"],
        leg_length_mm=b["leg"],
        leg_length_sections_mm=b["leg_sections"],
        z_registration_mm=b["z_registration"],
        side=side,
        tolerances=dict(TOLERANCES),
        within_tolerance=ok,
        proximal_rms_mm=b["res9"].rms,
        distal_rms_mm=b["res_d"].rms,
        scales=tuple(float(v) for v in b["s"]),
        input_to_frame=Tc @ b["to_w"] @ M,
        distal_reduction=Tc @ b["Td"] @ invert(Tc),
        displacement=b["D_case"],
        proximal_to_atlas=b["T9"] @ M,
        atlas=atlas.name,
        mirrored=mirrored,
        section_areas_mm2=(b["area_p"], b["area_d"]),
        comminution_volume_mm3=b["volume"],
        after_reduction=b["after"],
        rotation_ambiguous=ambiguous,
        fits_converged=converged,
        time_s=time.perf_counter() - t_start,
        timings=timings,
        section_levels_mm=(b["level_p"] - b["origin"][2], b["level_d"] - b["origin"][2]),
        axial_correction_mm=b["axial"],
        unreliable=unreliable,
        reasons=reasons,
        femoral_head_in_view=bool(head),
        side_check=side_check,
    )


#: proximal fits within this RMS ratio of the best ...
AMBIGUOUS_RMS_RATIO = 1.15
#: ... but turned by more than this about the shaft make the rotation ambiguous (deg)
AMBIGUOUS_TURN_DEG = 10.0


def _rivals(candidates) -> list:
    """The fits after the first that fit about as well but are turned apart about the shaft."""
    best = candidates[0][0]
    return [r for r, _ in candidates[1:] if _rival(r, best)]


def _rival(r, best) -> bool:
    """Whether fit ``r`` fits about as well as ``best`` but is turned apart about the shaft."""
    return bool(r.rms <= AMBIGUOUS_RMS_RATIO * best.rms
                and abs(_turn_deg(r.transform, best.transform)) > AMBIGUOUS_TURN_DEG)


def _ambiguous(candidates) -> bool:
    return bool(_rivals(candidates))


def _turn_deg(Ta, Tb) -> float:
    """How far the pose Ta is turned from Tb about the frame's z (the shaft), deg."""
    Rrel = Ta[:3, :3] @ Tb[:3, :3].T
    return float(np.degrees(np.arctan2(Rrel[1, 0], Rrel[0, 0])))


def _fit(rigid, prox, dist, comm, Pp, A, A_coarse, head, n_points, n_angles, rng,
         timings, hint, near_planar=False, refined=False, *, side: str) -> dict:
    """Steps 1 (9 DOF) to 3 from one rigid proximal alignment; its cost decides between
    proximal candidates. ``hint`` carries the first candidate's distal fit (in input
    coordinates) to start the next candidates' distal fits from. With ``refined`` the
    fits stop sooner: the refit on the whole surface finishes the chosen one."""
    t = time.perf_counter()
    tol = SAMPLED_TOLERANCE if refined else 1e-9
    Xp = apply(rigid.transform, Pp)
    A_prox = crop(A, Xp[:, 2].min() - 10.0, Xp[:, 2].max() + 10.0, "atlas (proximal part)")
    # a piece of shaft alone fixes neither the length scale nor, with another person's
    # shaft, an AP/ML aspect: one isotropic scale then; all three with the femoral head
    model = ScaledRigidModel((True, True, True) if head else (True, False, False))
    # the cut faces are deep inside the atlas already in the rigid pose: fit the 9 DOF to the
    # bone surface alone, untrimmed (trimmed scaled ICP can shrink into a false minimum)
    bone_p = ~end_fracture_faces(prox, A, "distal", rigid.transform, near_planar=near_planar)
    Pp_bone = sample(prox, n_points, rng, bone_p)
    start = rigid.transform
    res9, needed = None, []
    for m_try in (model, ScaledRigidModel((True, False, False))):
        try:
            res9 = icp(Pp_bone, A_prox, init=start, model=m_try, max_iterations=200,
                       tolerance=tol, normals=FIT_NORMALS)
        except KneenavError:
            continue
        s_try = axis_scales(res9.transform, start)
        if within_scale_range(s_try):
            break
        needed.append(" / ".join(dict.fromkeys(f"{v:.3f}" for v in s_try)))
        res9 = None
    if res9 is None:
        fits = (f" (its fit needed {' or '.join(dict.fromkeys(needed))})" if needed else "")
        raise KneenavError(
            f"the atlas could not be scaled to the proximal fragment within {SCALE_RANGE}"
            f"{fits}: the fragment does not look like this atlas's femur (a much larger or "
            "smaller bone, or another side); give another atlas (--atlas, several allowed: "
            "each is tried)")
    bone2 = ~end_fracture_faces(prox, A, "distal", res9.transform, near_planar=near_planar)
    first_start = start
    if (bone2 != bone_p).any():  # the scaled pose sees the cut faces differently: refit
        Pp_bone = sample(prox, n_points, rng, bone2)
        # from the fit's rigid part, so the result stays [diag(s) R | t] @ rigid start
        start = _scale(1.0 / axis_scales(res9.transform, start)) @ res9.transform
        try:
            res9b = icp(Pp_bone, A_prox, init=start, model=m_try, max_iterations=200,
                        tolerance=tol, normals=FIT_NORMALS)
            res9 = res9b
        except KneenavError:  # degenerate refit: keep the first fit and its start
            start = first_start
    if m_try.free_axes == (True, False, False) and not refined:  # composable: settle
        res9 = settled(res9, Pp_bone, A_prox, m_try)
    T9 = res9.transform
    s = axis_scales(T9, start)
    timings["proximal_s"] = timings.get("proximal_s", 0.0) + time.perf_counter() - t

    # 2. pieces rigidly into the atlas frame, the atlas scaled to the patient
    f = into_frame(prox, dist, A, T9, s, near_planar)
    to_w, A_w, prox_w, dist_w = f["to_w"], f["A_w"], f["prox_w"], f["dist_w"]
    mask_p, h_p, area_p = f["mask_p"], f["h_p"], f["area_p"]
    volume = mesh_volume_mm3(comm) if comm else 0.0
    gap_guess = volume / area_p

    # 3. the distal fragment to the atlas below the fracture
    t = time.perf_counter()
    # the atlas below the fracture, with room for an atlas shorter than the patient
    A_dist = crop(A_w, -np.inf, h_p + DISTAL_MARGIN_MM, "atlas (distal part)")
    Pd = sample(dist_w, n_points, rng)
    d_len = float(np.ptp((Pd - Pd.mean(0)) @ np.linalg.svd(Pd - Pd.mean(0),
                                                           full_matrices=False)[2][0]))
    zd_lo = A_dist.bounds[0, 2]
    levels = [zd_lo + d_len / 2, zd_lo + d_len / 2 + 25.0]
    condyles = reaches_end(Pd, prox_w.vertices.mean(axis=0))
    anchored = condyles and not far_end_cut(dist_w, prox_w.vertices.mean(axis=0))
    # as for the proximal piece: a voxel label's field-of-view cut is no planar facet, so a
    # widened metaphysis cut by it looks like the condyles; take the condyles as seen only
    # when the best fit reaches the atlas's distal end
    unsure = anchored and near_planar is not False
    if not anchored or unsure:  # a piece cut by the field of view does not reach the end
        levels.append(h_p - gap_guess - d_len / 2)
    dia_w = tuple(z / s[2] for z in diaphysis(A))
    if "distal_in_input" in hint:
        # the distal fragment's fit to the atlas hardly depends on the proximal candidate:
        # start from the first candidate's, moved into this candidate's frame
        init = hint["distal_in_input"] @ invert(to_w)
        anchored = hint["distal_anchored"]  # as the first candidate's fit resolved it
        rigid_d = icp(Pd, A_dist, init=init, model=RIGID, max_iterations=60,
                      trim_fraction=SCREEN_TRIM, tolerance=1e-6)
    else:
        Ad_pts = A_dist.sample(4000, np.random.default_rng(2))
        A_dist_coarse = crop(A_coarse.transformed(_scale(1.0 / s)), -np.inf,
                             h_p + DISTAL_MARGIN_MM)
        # (the bow of a distal piece of shaft, 60-110 mm, measured: turned 35 deg from the
        # atlas's where its fit was 110 deg off; so not used here)
        final_d = 1 if anchored and not unsure else 3

        def distal_search(P, away):  # also for the side check, on the mirrored fragment
            cand = starts(P, away, Ad_pts, levels, n_angles, proximal_up=False)
            timings.setdefault("distal_starts", len(cand))  # the given fragment's
            return multistart(P[:150], P, A_dist, cand, screen_surface=A_dist_coarse,
                              keep=5, final=final_d)

        found = distal_search(Pd, prox_w.vertices.mean(axis=0))
        if unsure:
            anchored = bool(apply(found[0][0].transform, Pd)[:, 2].min() < zd_lo + FLUSH_MM)
        # a distal piece of shaft (no condyles) leaves its periaxial angle as ambiguous
        # when screening fits turned apart fit about equally well; for a close fit judged
        # below on their full fits (screening fits stop early: an oracle's right one was
        # 0.37 mm RMS); a loose one keeps the screening's flag (measured: a 76 mm piece of
        # shaft fitted at 0.98 mm, cleared by its rival's full fit, was accepted 6.4 deg off
        # in varus/valgus)
        rivals = [] if anchored else _rivals(found)
        hint["distal_anchored"] = anchored
        # the condyles tell the side (no head in view); a voxel label's widened metaphysis
        # only where its fit reached the atlas's end (as for ``anchored`` above)
        if (anchored if unsure else condyles) and not head:
            t_side = time.perf_counter()
            hint["side_check"] = SideCheck(
                side, "condyles", float(found[0][0].rms),
                other_side_rms(distal_search, Pd, prox_w.vertices.mean(axis=0)))
            timings["side_check_s"] = time.perf_counter() - t_side
        rigid_d, _ = found[0]
    bone_d = ~end_fracture_faces(dist_w, A_w, "proximal", rigid_d.transform,
                                 near_planar=near_planar)
    Pd_bone = sample(dist_w, n_points, rng, bone_d)
    # point-to-plane steps shortened, not dropped: a shaft piece does not creep to the cap
    res_d = icp(Pd_bone, A_dist, init=rigid_d.transform, model=DAMPED_RIGID,
                normals=FIT_NORMALS, max_iterations=200, tolerance=tol)
    if not refined:
        res_d = settled(res_d, Pd_bone, A_dist, DAMPED_RIGID)
    if "distal_in_input" not in hint:  # this candidate ran the distal multistart
        hint["distal_ambiguous"] = bool(rivals) and (
            not res_d.rms <= MAX_SHAFT_RMS_MM
            or _rival_holds(rivals, res_d, Pd_bone, A_dist, tol))
    Td = res_d.transform
    hint.setdefault("distal_in_input", Td @ to_w)
    # the bow of a proximal piece of shaft against the atlas's, after the fit (None: not
    # measured)
    turns = [] if head else [bow_turn_deg(prox_w, np.eye(4), A_w.mesh, dia_w)]
    bow_ok = all(d is None or abs(d) <= BOW_TOLERANCE_DEG for d in turns)
    # the fragments' fracture surfaces one gap apart: a fit slid along the shaft is not
    mismatch = 0.0
    if anchored and not head:
        try:
            c_p, _ = cap_plane(prox_w, mask_p, "distal")
            c_d = apply(Td, cap_plane(dist_w, ~bone_d, "proximal")[0][None])[0]
            mismatch = float(c_p[2] - c_d[2] - gap_guess)
        except (KneenavError, ZeroDivisionError):
            mismatch = 0.0
    timings["distal_s"] = timings.get("distal_s", 0.0) + time.perf_counter() - t
    return {"cost": res9.rms**2 + res_d.rms**2 + (mismatch / AXIAL_SIGMA_MM) ** 2,
            "side_check": hint.get("side_check"),
            "distal_ambiguous": bool(hint.get("distal_ambiguous", False)),
            "axial_mismatch_mm": mismatch, "bow_ok": bow_ok,
            "bow_turn": [None if d is None else round(d, 1) for d in turns], "res9": res9,
            "res_d": res_d, "s": s, **f, "T9": T9, "Td": Td, "volume": volume,
            "model": m_try}


def _rival_holds(rivals, res_d, points, surface, tol) -> bool:
    """True when a rival screening fit of a distal piece of shaft, fitted like the chosen
    one, still fits about as well while turned apart from it about the shaft."""
    for r in rivals:
        try:
            full = icp(points, surface, init=r.transform, model=DAMPED_RIGID,
                       normals=FIT_NORMALS, max_iterations=200, tolerance=tol)
        except KneenavError:
            continue
        if _rival(full, res_d):
            return True
    return False


def _measure(b: dict, atlas_side: str, near_planar: bool = False) -> dict:
    """Step 4 for the chosen fit: decomposition about the case origin, leg length, the
    axial position from it, contact after reduction."""
    A_w, prox_w, mask_p, origin = b["A_w"], b["prox_w"], b["mask_p"], b["origin"]
    level_p, area_p, volume, Td = b["level_p"], b["area_p"], b["volume"], b["Td"]
    Tc = _translation(-origin)
    dist_red = _moved(b["dist_w"], Td)
    mask_d = end_fracture_faces(dist_red, A_w, "proximal", near_planar=near_planar)
    h_d = full_section_level(dist_red.vertices[:, 2], dist_red.faces, mask_d, "proximal")
    area_d = section_area(dist_red, [0, 0, h_d - FULL_SECTION_OFFSET_MM], [0, 0, 1])
    leg_sections = leg_length_mm(volume, [area_p, area_d])
    leg = atlas_leg_length_mm(volume, prox_w, mask_p, A_w,
                      [(level_p, area_p), (h_d - FULL_SECTION_OFFSET_MM, area_d)])
    # the axial position from the leg length, not from the atlas's length: the reduced
    # fragment's fracture plane sits ``leg`` below the proximal one (measured at the
    # proximal fracture surface's centre)
    c_p, _ = cap_plane(prox_w, mask_p, "distal")
    c_d, n_d = cap_plane(dist_red, mask_d, "proximal")
    z_b = c_d[2] - (n_d[:2] @ (c_p[:2] - c_d[:2])) / n_d[2]
    axial = (c_p[2] - z_b) - leg
    z_registration = decompose(recentre(invert(Td), origin), atlas_side).z_mm
    Td = _translation([0.0, 0.0, axial]) @ Td
    dist_red = _moved(dist_red, _translation([0.0, 0.0, axial]))
    D_case = recentre(invert(Td), origin)
    m = decompose(D_case, atlas_side)
    after = contact(prox_w, dist_red)
    return {**b, "m": m, "leg": leg, "leg_sections": leg_sections,
            "z_registration": z_registration, "Tc": Tc, "Td": Td, "D_case": D_case,
            "area_d": area_d, "after": after, "axial": float(axial),
            "level_d": h_d - FULL_SECTION_OFFSET_MM + axial}
