"""Issue 8.1: the knee centre on notch-gap femurs, and detection checking its own result."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import femur_path

from kneenav.anatomy import detect_landmarks
from kneenav.anatomy.plausibility import PlausibleFemur, check_plausible
from kneenav.errors import KneenavError
from kneenav.surface import Surface


@pytest.fixture(scope="module")
def femur(request):
    cache = {}

    def get(name):
        if name not in cache:
            s = Surface.load(femur_path(f"{name}.ply"))
            cache[name] = (s, detect_landmarks(s))
        return cache[name]

    return get


def carve_notch_roof(s: Surface, lm, depth_mm: float) -> Surface:
    """The femur with its notch roof and the posterior metaphysis above it pushed anteriorly
    by ``depth_mm`` (a smooth bump 6 mm wide about the mechanical axis; epicondyles and hip
    untouched): the hip -> epicondyle-midpoint line then runs through the notch without
    touching bone. The clean knee centre moves to ``knee + depth_mm * ap_axis``."""
    Vf = lm.to_frame(s.vertices)
    z = Vf[:, 2]
    window = np.clip((45 - z) / 10, 0, 1) * np.clip((z + 25) / 10, 0, 1)
    Vf[:, 1] += depth_mm * np.exp(-Vf[:, 0] ** 2 / (2 * 6.0**2)) * window
    F = lm.frame()
    return Surface(Vf @ F[:3, :3].T + F[:3, 3], s.faces, name=f"{s.name} (notch roof carved)")


@pytest.mark.parametrize("name,tol", [("LHDL_CT_femur_r", 2.5), ("MC22_femur_r", 5.0)])
def test_knee_centre_of_a_notch_gap_femur_is_the_notch_roof(femur, name, tol):
    s, lm = femur(name)
    carved = carve_notch_roof(s, lm, 6.0)
    # the line through hip centre and epicondyle midpoint meets no distal bone any more
    epi = 0.5 * (lm.medial_epicondyle + lm.lateral_epicondyle)
    down = (epi - lm.hip_center) / np.linalg.norm(epi - lm.hip_center)
    hits, _, _ = carved.mesh.ray.intersects_location([lm.hip_center], [down], multiple_hits=True)
    assert ((hits - lm.hip_center) @ down).max() < 100.0  # only the femoral head's exit
    got = detect_landmarks(carved)
    expected = lm.knee_center + 6.0 * lm.ap_axis
    assert np.linalg.norm(got.knee_center - expected) < tol
    assert got.info["knee_center_from"].startswith("notch roof")
    assert carved.closest(got.knee_center[None]).distances[0] < 0.01


def test_noisy_left_femur_knee_centre(femur):
    """MC22_femur_l with 0.1 mm Gaussian vertex noise (seed 1): 23 mm mechanical axis before."""
    s, lm = femur("MC22_femur_l")
    rng = np.random.default_rng(1)
    noisy = Surface(s.vertices + rng.normal(scale=0.1, size=s.vertices.shape), s.faces,
                    name="MC22_femur_l + 0.1 mm noise")
    got = detect_landmarks(noisy)
    assert np.linalg.norm(got.knee_center - lm.knee_center) < 3.0
    length = np.linalg.norm(got.hip_center - got.knee_center)
    assert abs(length - np.linalg.norm(lm.hip_center - lm.knee_center)) < 3.0


def test_real_femurs_pass_their_checks_and_keep_the_axis_exit(femur):
    for name in ("LHDL_CT_femur_r", "MC22_femur_r", "MC22_femur_l"):
        s, lm = femur(name)
        assert lm.info["knee_center_from"] == "mechanical axis exit"
        check_plausible(lm, name, s.vertices)


@pytest.mark.parametrize("change,check", [
    (lambda lm: {"knee_center": lm.hip_center - 20.0 * lm.mechanical_axis},
     "mechanical axis"),
    (lambda lm: {"lateral_epicondyle": lm.medial_epicondyle + 0.4 * (
        lm.lateral_epicondyle - lm.medial_epicondyle)}, "epicondylar width"),
    (lambda lm: {"medial_posterior_condyle": lm.medial_epicondyle + 2.0 * lm.ap_axis},
     "medial posterior condyle"),
    (lambda lm: {"ml_width_mm": 300.0}, "ML width"),
    (lambda lm: {"info": {**lm.info, "head_radius_mm": 60.0}}, "head radius"),
])
def test_each_check_names_the_bone_and_the_check(femur, change, check):
    s, lm = femur("LHDL_CT_femur_r")
    bad = replace(lm, **change(lm))
    with pytest.raises(KneenavError, match=f"LHDL femur 7.*{check}"):
        check_plausible(bad, "LHDL femur 7", s.vertices)


def test_hip_and_knee_must_sit_at_the_ends_of_the_bone(femur):
    s, lm = femur("LHDL_CT_femur_r")
    z = lm.mechanical_axis
    up = replace(lm, knee_center=lm.knee_center + 120.0 * z, hip_center=lm.hip_center + 120.0 * z)
    with pytest.raises(KneenavError, match="knee centre's height"):
        check_plausible(up, "bone", s.vertices, PlausibleFemur(knee_to_epicondyles_mm=500.0))
    down = replace(lm, hip_center=lm.hip_center - 100.0 * z)
    with pytest.raises(KneenavError, match="hip centre's depth"):
        check_plausible(down, "bone", s.vertices, PlausibleFemur(mechanical_axis_mm=(1, 1e4)))


def test_ap_axis_along_the_epicondyles_refused(femur):
    s, lm = femur("LHDL_CT_femur_r")
    e = lm.lateral_epicondyle - lm.medial_epicondyle
    bad = replace(lm, trochlear_groove=lm.intercondylar_notch + 0.9 * e + 10 * lm.ap_axis)
    with pytest.raises(KneenavError, match="AP axis"):
        check_plausible(bad, "bone")


def test_cli_landmarks_refuses_with_one_error_line(femur, tmp_path, capsys):
    """A femur scaled to 70 % (a 285 mm mechanical axis) is refused, naming file and check."""
    import trimesh

    from kneenav.cli import main

    s, _ = femur("MC22_femur_r")
    small = tmp_path / "small_femur.ply"
    trimesh.Trimesh(0.7 * s.vertices, s.faces, process=False).export(small)
    rc = main(["landmarks", str(small)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("error:")
    assert "small_femur.ply" in err[0] and "mechanical axis" in err[0]


def test_noisy_posed_variants_are_right_or_refused(femur):
    """A few of benchmarks/bench_detection_robustness.py's variants (MC22_femur_l, 0.2 mm
    noise: 11 of 20 silently wrong before): each is refused or within 5 mm of the truth."""
    from scipy.spatial.transform import Rotation

    from kneenav.transforms import from_rotation_translation

    s, lm = femur("MC22_femur_l")
    rng = np.random.default_rng(0)  # 3 of these 4 were 7-383 mm off before
    outcomes = []
    for k in range(4):
        R = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        T = from_rotation_translation(R, rng.uniform(-300, 300, size=3))
        moved = s.transformed(T)
        V = moved.vertices + rng.normal(scale=0.2, size=moved.vertices.shape)
        ref = lm.transformed(T)
        try:
            got = detect_landmarks(Surface(V, moved.faces, name=f"variant {k}"))
        except KneenavError as exc:
            assert f"variant {k}" in str(exc)
            outcomes.append("refused")
            continue
        assert np.linalg.norm(got.knee_center - ref.knee_center) < 5.0
        assert np.linalg.norm(got.hip_center - ref.hip_center) < 5.0
        outcomes.append("ok")
    assert outcomes.count("ok") >= 2, outcomes


@pytest.mark.parametrize("pose", [4, 16])
def test_sparse_outline_bins_do_not_fake_the_trochlear_groove(femur, pose):
    """benchmarks/bench_detection_robustness.py's MC22_femur_l poses 4 and 16 at 0.2 mm
    noise: a 1 mm profile bin without anterior outline points looked like a 35 mm deep
    groove, Whiteside's line came out 14-166 deg to the epicondylar axis and detection was
    refused; the dense-section retry finds the groove."""
    from scipy.spatial.transform import Rotation

    from kneenav.transforms import apply, from_rotation_translation

    s, lm = femur("MC22_femur_l")
    rng = np.random.default_rng([0, 2, 200])  # the benchmark's stream for this bone / noise
    for k in range(pose + 1):
        R = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        if k % 2 == 1:
            R = R @ np.diag([1.0, -1.0, -1.0])
        T = from_rotation_translation(R, rng.uniform(-300, 300, size=3))
        noise = rng.normal(scale=0.2, size=s.vertices.shape)
    V = apply(T, s.vertices) + noise
    F = s.faces if np.linalg.det(T[:3, :3]) > 0 else s.faces[:, ::-1]
    got = detect_landmarks(Surface(V, F, name=f"pose {pose}"))
    ref = lm.transformed(T)
    angle = np.degrees(np.arccos(np.clip(got.ap_axis @ ref.ap_axis, -1, 1)))
    assert angle < 10.0
    # the groove lies on the anterior outline (the sections' height follows the detected
    # epicondyles, which the noise moves by several mm), not beside the notch
    assert (got.trochlear_groove - got.intercondylar_notch) @ ref.ap_axis > 20.0
