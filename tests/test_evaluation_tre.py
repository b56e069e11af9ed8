"""TRE sign conventions on constructed cases (left and right), affine images, alignment."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from kneenav import Surface
from kneenav.anatomy.landmarks import FemurLandmarks
from kneenav.atlas import load_default_atlas
from kneenav.errors import KneenavError
from kneenav.evaluation import (
    TRE_FIELDS,
    digitize,
    initial_alignment,
    mirror_transform,
    signed_plane_angle_deg,
    tre,
)
from kneenav.registration import register, rigid_icp
from kneenav.transforms import apply, compose, rotation_about_axis

FEMURS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "femurs"


@pytest.fixture(scope="module")
def right_atlas():
    p = FEMURS / "LHDL_CT_femur_r.ply"
    if not p.exists():
        pytest.skip(f"shared femur mesh {p} not available")
    a = load_default_atlas()
    return a.surface, a.require_landmarks()


@pytest.fixture(scope="module")
def left_atlas(right_atlas):
    s, L = right_atlas
    M = mirror_transform(L)
    return s.transformed(M), L.transformed(M)


def _distal_rotated(surface: Surface, L: FemurLandmarks, R: np.ndarray, move_distal: bool):
    """Patient = atlas whose distal femur is rotated by R about the knee centre.

    The digitized distal surface moves with R; hip centre and shaft (anatomic axis) stay.
    ``move_distal``: the distal landmarks (knee, epicondyles, condyles, Whiteside's line)
    move with the surface; otherwise they stay too (the distal shape is rotated relative
    to *all* the patient's true landmarks, which is what puts an error on the AP axis).
    """
    from dataclasses import replace

    moved = L.transformed(R) if move_distal else L
    lm = replace(moved, hip_center=L.hip_center, anatomic_axis_point=L.anatomic_axis_point,
                 anatomic_axis_direction=L.anatomic_axis_direction)
    return surface.transformed(R), lm


def _points(surface, L, n=400, seed=3):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return digitize(surface, L, n, np.random.default_rng(seed))


def _case(atlas, patient_side_atlas, kind, move_distal=False):
    """Rotate the patient's distal femur 3 deg into varus / extension / external rotation."""
    s, L = patient_side_atlas
    F = L.frame()
    x, y, z = F[:3, 0], F[:3, 1], F[:3, 2]
    sg = L.side_sign
    axis = {"varus": sg * y, "extension": x, "external": -sg * z}[kind]
    R = rotation_about_axis(axis, 3.0, L.knee_center)
    ps, plm = _distal_rotated(s, L, R, move_distal)
    P = _points(ps, plm)
    T0 = initial_alignment(plm, atlas[1])
    res = rigid_icp(P, atlas[0], T0)
    return tre(plm, res.transform, atlas[1], rms=res.rms)


EXPECTED = {
    "varus": {"mech_frontal_deg": 3.0, "anat_frontal_deg": 3.0, "mech_sagittal_deg": 0.0,
              "anat_sagittal_deg": 0.0, "ap_transverse_deg": 0.0, "ap_sagittal_deg": 0.0},
    "extension": {"mech_sagittal_deg": 3.0, "anat_sagittal_deg": 3.0, "ap_sagittal_deg": 3.0,
                  "mech_frontal_deg": 0.0, "ap_transverse_deg": 0.0},
    "external": {"ap_transverse_deg": 3.0, "ap_sagittal_deg": 0.0, "mech_frontal_deg": 0.0,
                 "mech_sagittal_deg": 0.0},
}
#: the distal landmarks move with the distal femur: only the hip/shaft axes see it
EXPECTED_MOVED = {
    # (the AP axis is Whiteside's line projected perpendicular to the *mechanical* axis, so
    # with a tilted Whiteside line a varus distal femur also turns it a little: not pinned)
    "varus": {"mech_frontal_deg": 3.0, "anat_frontal_deg": 3.0, "ap_sagittal_deg": 0.0},
    "extension": {"mech_sagittal_deg": 3.0, "anat_sagittal_deg": 3.0, "ap_sagittal_deg": 0.0,
                  "mech_frontal_deg": 0.0},
    "external": {"ap_transverse_deg": 0.0, "mech_frontal_deg": 0.0, "mech_sagittal_deg": 0.0},
}


@pytest.mark.parametrize("move_distal", [False, True])
@pytest.mark.parametrize("kind", ["varus", "extension", "external"])
@pytest.mark.parametrize("sides", ["right/right", "left/left", "left/right"])
def test_sign_conventions(kind, sides, move_distal, right_atlas, left_atlas):
    patient_side, atlas_side = sides.split("/")
    atlas = right_atlas if atlas_side == "right" else left_atlas
    patient = right_atlas if patient_side == "right" else left_atlas
    e = _case(atlas, patient, kind, move_distal)
    for f, v in (EXPECTED_MOVED if move_distal else EXPECTED)[kind].items():
        assert getattr(e, f) == pytest.approx(v, abs=0.1), (f, e)
    # rotation about the knee centre: the knee centre itself does not move
    assert abs(e.knee_ml_mm) < 0.1 and abs(e.knee_ap_mm) < 0.1
    assert e.rms_mm < 1e-3


def test_knee_centre_signs(right_atlas, left_atlas):
    for _s, L in (right_atlas, left_atlas):
        lat = L.lateral_direction
        ant = L.ap_axis
        # patient's true knee centre 2 mm medial and 1 mm posterior of the atlas's:
        # the estimate (atlas) is then lateral (+) and anterior (+)
        from dataclasses import replace

        plm = replace(L, knee_center=L.knee_center - 2.0 * lat - 1.0 * ant)
        e = tre(plm, np.eye(4), L)
        assert e.knee_ml_mm == pytest.approx(2.0, abs=1e-6)
        assert e.knee_ap_mm == pytest.approx(1.0, abs=1e-6)


def test_identity_transform_gives_zero(right_atlas):
    _, L = right_atlas
    e = tre(L, np.eye(4), L, rms=0.0)
    assert max(e.max_abs()) < 1e-9
    assert set(TRE_FIELDS) <= set(e.as_dict())


def test_affine_image_of_atlas(right_atlas):
    s, L = right_atlas
    rng = np.random.default_rng(7)
    A = np.eye(4)
    A[:3, :3] = np.diag([1.08, 0.93, 1.05]) + 0.03 * rng.normal(size=(3, 3))
    A[:3, 3] = [5.0, -3.0, 8.0]
    T = compose(rotation_about_axis([0.3, 1, 0.2], 20.0, L.knee_center), A)
    ps, plm = s.transformed(T), L.transformed(T)
    P = _points(ps, plm, n=500)
    res = register(P, s, initial_alignment(plm, L), model="affine")
    e = tre(plm, res.transform, L, rms=res.rms)
    mm, deg = e.max_abs()
    assert mm < 0.1 and deg < 0.1, e


def test_initial_alignment_superimposes_frames(right_atlas, left_atlas):
    s, L = right_atlas
    T = compose(rotation_about_axis([1, 2, 3], 40.0), np.diag([1.1, 1.1, 1.1, 1.0]))
    T[:3, 3] = [10, 20, 30]
    plm = L.transformed(T)
    A = initial_alignment(plm, L)
    back = plm.transformed(A)
    assert np.allclose(back.knee_center, L.knee_center, atol=1e-9)
    assert np.allclose(back.mechanical_axis, L.mechanical_axis, atol=1e-9)
    assert np.allclose(back.ap_axis, L.ap_axis, atol=1e-9)
    assert back.ml_width_mm == pytest.approx(L.ml_width_mm)
    assert back.ap_depth_mm == pytest.approx(L.ap_depth_mm)
    # left patient, right atlas: mirrored (det < 0), lands on the right atlas's frame
    lefty = left_atlas[1]
    Am = initial_alignment(lefty, L)
    assert np.linalg.det(Am[:3, :3]) < 0
    mirrored = lefty.transformed(Am)
    assert mirrored.side == "right"
    assert np.allclose(mirrored.frame(), L.frame(), atol=1e-9)
    assert np.allclose(apply(Am, lefty.hip_center[None])[0], L.hip_center, atol=1e-6)
    with pytest.raises(KneenavError, match="mirror"):
        initial_alignment(lefty, L, mirror=False)


def test_signed_plane_angle():
    assert signed_plane_angle_deg([1, 0, 0], [0, 1, 0], [0, 0, 1]) == pytest.approx(90.0)
    assert signed_plane_angle_deg([1, 0, 5], [0, 1, -3], [0, 0, 1]) == pytest.approx(90.0)
    assert signed_plane_angle_deg([0, 1, 0], [1, 0, 0], [0, 0, 1]) == pytest.approx(-90.0)
