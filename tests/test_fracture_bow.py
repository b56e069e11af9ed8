"""The shaft's anterior bow as a periaxial cue: measured on a real femur, it follows a turn
of the bone about its shaft, and a fit turned away from it is re-ranked behind one that
agrees."""

import numpy as np
import pytest
import trimesh
from conftest import femur_path

from kneenav import Surface
from kneenav.anatomy.detection import detect_landmarks
from kneenav.fracture.bow import (
    BOW_TOLERANCE_DEG,
    bow_deg,
    bow_turn_deg,
    cap_free_window,
    diaphysis,
)
from kneenav.fracture.frame import fracture_frame
from kneenav.transforms import invert


@pytest.fixture(scope="module")
def femur_in_frame():
    s = Surface.load(femur_path("MC22_femur_r.ply"))
    return s.transformed(invert(fracture_frame(detect_landmarks(s))))


def _turn(deg):
    a = np.radians(deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return T


def test_bow_points_the_same_way_as_measured_on_the_study_femurs(femur_in_frame):
    lo, hi = diaphysis(femur_in_frame)
    # the study femurs and the LHDL atlas: -71 to -110 deg over the middle of the shaft
    assert -125.0 < bow_deg(femur_in_frame.mesh, lo, hi) < -75.0
    assert bow_deg(femur_in_frame.mesh, lo, lo + 20.0) is None  # too short a stretch


@pytest.mark.parametrize("deg", [0.0, 35.0, 170.0, -90.0])
def test_bow_turn_follows_a_turn_about_the_shaft(femur_in_frame, deg):
    lo, hi = diaphysis(femur_in_frame)
    piece = trimesh.intersections.slice_mesh_plane(
        trimesh.intersections.slice_mesh_plane(femur_in_frame.mesh, [0, 0, 1], [0, 0, lo],
                                               cap=True),
        [0, 0, -1], [0, 0, lo + 100.0], cap=True)
    w = cap_free_window(piece)
    assert lo < w[0] < lo + 5.0 and lo + 95.0 < w[1] < lo + 100.0  # caps excluded
    d = bow_turn_deg(piece, _turn(deg), femur_in_frame.mesh, (lo, hi))
    assert abs((d - deg + 180.0) % 360.0 - 180.0) < 3.0
    assert (abs(d) <= BOW_TOLERANCE_DEG) == (abs(deg) <= BOW_TOLERANCE_DEG)


def test_a_turned_fit_is_ranked_behind_one_whose_bow_agrees(femur_in_frame):
    from kneenav.fracture.align import Start
    from kneenav.fracture.bow import bow_checked
    from kneenav.registration import RegistrationResult
    from kneenav.transforms import apply

    lo, hi = diaphysis(femur_in_frame)
    piece = trimesh.intersections.slice_mesh_plane(
        trimesh.intersections.slice_mesh_plane(femur_in_frame.mesh, [0, 0, 1], [0, 0, lo],
                                               cap=True),
        [0, 0, -1], [0, 0, lo + 100.0], cap=True)
    pts = np.asarray(trimesh.sample.sample_surface(piece, 300, seed=1)[0])
    c = pts.mean(axis=0)
    shift = np.eye(4)
    shift[:3, 3] = c
    turned = shift @ _turn(170.0) @ invert(shift)  # turned about the piece's own axis

    def result(T, rms):
        return RegistrationResult(transform=T, rms=rms, iterations=1, converged=True,
                                  rms_history=(rms,), model="rigid", n_points=300,
                                  n_correspondences=300)

    st = Start(np.eye(4), 0.0, 0.0)
    # the turned fit has the lower RMS (as on a near-cylindrical shaft): the bow overrules it
    out, ok = bow_checked([(result(turned, 0.5), st), (result(np.eye(4), 1.0), st)], piece,
                          pts, femur_in_frame, (lo, hi), keep=3)
    assert ok
    assert np.abs(apply(out[0][0].transform, pts) - pts).max() < 0.5
