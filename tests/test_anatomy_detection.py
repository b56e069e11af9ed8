"""Landmark detection on the real femurs: equivariance, resolution, bilateral, plausibility."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from kneenav.anatomy import detect_landmarks, fit_sphere, mirror, reflection
from kneenav.anatomy.detection import measurements
from kneenav.anatomy.landmarks import POINT_FIELDS
from kneenav.errors import KneenavError
from kneenav.surface import Surface
from kneenav.transforms import from_rotation_translation, rotation_about_axis

DATA = Path(__file__).parents[1].parent / "shared" / "data" / "femurs"
NAMES = ("LHDL_CT_femur_r", "MC22_femur_r", "MC22_femur_l")
pytestmark = pytest.mark.skipif(
    not all((DATA / f"{n}.ply").exists() for n in NAMES),
    reason=f"shared femur meshes {', '.join(n + '.ply' for n in NAMES)} not available in {DATA}")


@pytest.fixture(scope="module")
def femurs():
    out = {}
    for n in NAMES:
        s = Surface.load(DATA / f"{n}.ply")
        out[n] = (s, detect_landmarks(s))
    return out


def _angle(a, b):
    return np.degrees(np.arccos(np.clip(np.dot(a, b), -1, 1)))


def _assert_same(lm_a, lm_b, tol_mm, tol_deg):
    assert lm_a.side == lm_b.side
    for n in POINT_FIELDS:
        d = np.linalg.norm(getattr(lm_a, n) - getattr(lm_b, n))
        assert d < tol_mm, f"{n} moved {d:.2f} mm"
    for ax in ("mechanical_axis", "ap_axis", "epicondylar_axis", "anatomic_axis_direction"):
        a = _angle(getattr(lm_a, ax), getattr(lm_b, ax))
        assert a < tol_deg, f"{ax} turned {a:.2f} deg"


# ----------------------------------------------------------------- sphere fit
def test_fit_sphere_exact_and_noisy():
    rng = np.random.default_rng(1)
    d = rng.normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 2] > -0.3]  # a cap, as a femoral head is
    c0, r0 = np.array([10.0, -40.0, 300.0]), 23.5
    c, r, rms = fit_sphere(c0 + r0 * d)
    assert np.allclose(c, c0, atol=1e-6) and abs(r - r0) < 1e-6 and rms < 1e-6
    P = c0 + r0 * d + rng.normal(scale=0.2, size=d.shape)
    c, r, rms = fit_sphere(P)
    assert np.linalg.norm(c - c0) < 0.1 and abs(r - r0) < 0.1 and 0.1 < rms < 0.3
    with pytest.raises(KneenavError):
        fit_sphere(np.zeros((3, 3)))


# ----------------------------------------------------------------- equivariance
def _random_rigid(rng, upside_down=False):
    from scipy.spatial.transform import Rotation

    R = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
    if upside_down:
        R = R @ np.diag([1.0, -1.0, -1.0])
    return from_rotation_translation(R, rng.uniform(-300, 300, size=3))


@pytest.mark.parametrize("name", ["LHDL_CT_femur_r", "MC22_femur_l"])
def test_landmarks_move_with_the_bone(femurs, name):
    s, lm = femurs[name]
    rng = np.random.default_rng(7)
    for k in range(5):
        T = _random_rigid(rng, upside_down=k % 2 == 1)
        moved = detect_landmarks(s.transformed(T))
        _assert_same(moved, lm.transformed(T), 0.5, 0.5)


@pytest.mark.parametrize("name", ["LHDL_CT_femur_r", "MC22_femur_r"])
def test_mirrored_mesh_is_the_other_side(femurs, name):
    s, lm = femurs[name]
    rng = np.random.default_rng(3)
    for _ in range(2):
        n = rng.normal(size=3)
        T = _random_rigid(rng) @ reflection(rng.uniform(-50, 50, 3), n)
        got = detect_landmarks(s.transformed(T))
        expect = lm.transformed(T)
        assert expect.side != lm.side
        _assert_same(got, expect, 0.5, 0.5)


def test_mirror_helper(femurs):
    s, lm = femurs["MC22_femur_r"]
    ms, mlm, T = mirror(s, lm)
    assert mlm.side == "left" and np.linalg.det(T[:3, :3]) < 0
    assert ms.mesh.volume > 0  # faces flipped: still outward
    _assert_same(detect_landmarks(ms), mlm, 0.5, 0.5)
    back, blm, _ = mirror(ms, mlm)
    assert blm.side == "right" and np.allclose(back.vertices, s.vertices, atol=1e-9)


def test_stable_under_decimation(femurs):
    import fast_simplification

    s, lm = femurs["LHDL_CT_femur_r"]
    V, F = fast_simplification.simplify(s.vertices, s.faces, target_reduction=0.5)
    dec = detect_landmarks(Surface(V, F, name="decimated"))
    for n in POINT_FIELDS:
        assert np.linalg.norm(getattr(dec, n) - getattr(lm, n)) < 1.5, n


# ----------------------------------------------------------------- bilateral / plausibility
def test_bilateral_consistency(femurs):
    sl, left = femurs["MC22_femur_l"]
    sr, right = femurs["MC22_femur_r"]
    _, right_m, _ = mirror(sr, right)
    assert left.side == "left" and right_m.side == "left"
    # The two MRI heads differ by ~1.8 mm in these meshes whatever the fit (vertex, area-
    # sampled, capped, Cauchy loss all give 23.7-23.9 vs 21.8-22.2 mm), so 2.0 mm here.
    assert abs(left.info["head_radius_mm"] - right_m.info["head_radius_mm"]) < 2.0
    assert abs(left.ml_width_mm - right_m.ml_width_mm) < 3.0
    assert abs(left.mechanical_anatomic_angle_deg - right_m.mechanical_anatomic_angle_deg) < 1.5


@pytest.mark.parametrize("name", NAMES)
def test_plausible_anatomy(femurs, name):
    s, lm = femurs[name]
    assert lm.side == ("right" if name.endswith("_r") else "left")
    m = measurements(lm)
    assert 3 <= m["mechanical_anatomic_angle_deg"] <= 9
    assert 18 <= lm.info["head_radius_mm"] <= 30
    assert 65 <= m["epicondylar_width_mm"] <= 100
    assert abs(m["ap_vs_epicondylar_angle_deg"] - 90) <= 10
    assert 60 <= lm.ml_width_mm <= 100 and 50 <= lm.ap_depth_mm <= 80
    # landmarks lie on (or, for the centres and axis point, inside) the bone
    on = ["medial_epicondyle", "lateral_epicondyle", "medial_posterior_condyle",
          "lateral_posterior_condyle", "trochlear_groove", "intercondylar_notch", "knee_center"]
    d = s.closest(np.array([getattr(lm, n) for n in on])).distances
    assert d.max() < 0.01
    assert s.signed_distance(lm.hip_center[None])[0] < -10


@pytest.mark.parametrize("name", ["MC22_femur_r", "MC22_femur_l"])
def test_frame_orthonormal_and_same_meaning_both_sides(femurs, name):
    s, lm = femurs[name]
    F = lm.frame()
    R = F[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(F[:3, 3], lm.knee_center)
    x, y, z = R.T
    assert np.allclose([lm.sagittal_normal @ x, lm.frontal_normal @ y, lm.transverse_normal @ z], 1)
    # lateral points at the lateral epicondyle, anterior at the groove, proximal at the hip
    assert (lm.lateral_epicondyle - lm.medial_epicondyle) @ lm.lateral_direction > 60
    assert (lm.trochlear_groove - lm.intercondylar_notch) @ y > 20
    assert (lm.hip_center - lm.knee_center) @ z > 350
    # +x is the patient's right on both sides
    assert np.sign(x @ lm.lateral_direction) == (1 if lm.side == "right" else -1)
    # flexing the hip (rotation about +x, right-hand rule) brings the knee anterior on both
    T = rotation_about_axis(lm.sagittal_normal, 10.0, lm.hip_center)
    flexed = lm.transformed(T)
    assert (flexed.knee_center - lm.knee_center) @ y > 50
    re = detect_landmarks(s.transformed(T))
    sag = np.degrees(np.arctan2(re.mechanical_axis @ y, re.mechanical_axis @ z))
    assert sag < -9  # the mechanical axis (knee->hip) now leans posterior in the old frame


def test_transformed_rigid_and_affine(femurs):
    _, lm = femurs["LHDL_CT_femur_r"]
    rng = np.random.default_rng(0)
    T = _random_rigid(rng)
    t = lm.transformed(T)
    for n in POINT_FIELDS:
        assert np.allclose(getattr(t, n), T[:3, :3] @ getattr(lm, n) + T[:3, 3])
    assert np.allclose(t.anatomic_axis_direction, T[:3, :3] @ lm.anatomic_axis_direction)
    assert np.isclose(t.ml_width_mm, lm.ml_width_mm) and t.side == lm.side
    A = np.eye(4)
    A[:3, :3] = np.diag([1.1, 0.9, 1.05]) @ T[:3, :3]
    a = lm.transformed(A)
    assert np.allclose(a.hip_center, A[:3, :3] @ lm.hip_center)
    d = A[:3, :3] @ lm.anatomic_axis_direction
    assert np.allclose(a.anatomic_axis_direction, d / np.linalg.norm(d))
    assert np.isclose(np.linalg.norm(a.anatomic_axis_direction), 1.0)
    assert lm.transformed(np.diag([-1.0, 1, 1, 1])).side == "left"


# ----------------------------------------------------------------- errors
def test_contradicting_side(femurs):
    s, _ = femurs["MC22_femur_l"]
    with pytest.raises(KneenavError, match="left femur"):
        detect_landmarks(s, side="right")
    assert detect_landmarks(s, side="left").side == "left"
    with pytest.raises(KneenavError, match="side"):
        detect_landmarks(s, side="up")


def test_metres_refused(femurs):
    s, _ = femurs["LHDL_CT_femur_r"]
    m = trimesh.Trimesh(s.vertices * 1e-3, s.faces, process=False)
    with pytest.raises(KneenavError, match="metres"):
        detect_landmarks(m)


def _cut(s, lm, keep_fraction_from_knee):
    z = lm.mechanical_axis
    length = np.linalg.norm(lm.hip_center - lm.knee_center)
    origin = lm.knee_center + keep_fraction_from_knee * length * z
    # flatten everything beyond the plane onto it: still closed, no capping library needed
    V = s.vertices.copy()
    h = (V - origin) @ z
    V[h > 0] -= np.outer(h[h > 0], z)
    return trimesh.Trimesh(V, s.faces, process=False)


def test_truncated_femur_refused(femurs):
    s, lm = femurs["LHDL_CT_femur_r"]
    with pytest.raises(KneenavError, match="long"):
        detect_landmarks(_cut(s, lm, 0.45))


def test_headless_femur_refused(femurs):
    s, lm = femurs["LHDL_CT_femur_r"]
    # cut 30 mm below the head centre along the mechanical axis: head and neck gone
    with pytest.raises(KneenavError, match="head"):
        detect_landmarks(_cut(s, lm, 0.9))


def test_open_and_broken_meshes_refused(femurs):
    s, lm = femurs["LHDL_CT_femur_r"]
    far = np.linalg.norm(s.mesh.triangles_center - lm.trochlear_groove, axis=1) > 5.0
    open_mesh = trimesh.Trimesh(s.vertices, s.faces[far], process=False)
    with pytest.raises(KneenavError, match="open"):
        detect_landmarks(open_mesh)
    other = s.mesh.copy()
    other.apply_translation([500.0, 0, 0])
    two = trimesh.util.concatenate([s.mesh, other])
    with pytest.raises(KneenavError, match="pieces"):
        detect_landmarks(two)
    with pytest.raises(KneenavError):
        detect_landmarks("not a mesh")
