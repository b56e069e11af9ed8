"""The synthetic cohort's ground truth: landmarks move exactly as the deformation phi does.

Known deformations with closed-form answers, phi applied point by point, and landmarks
detected on a deformed real femur against the carried landmarks. Each test fails when
``deform_landmarks`` returns the base landmarks unchanged (checked by hand).
"""

from __future__ import annotations

import numpy as np
import pytest

from kneenav.anatomy.landmarks import POINT_FIELDS
from kneenav.atlas import load_default_atlas
from kneenav.cohort import PARAMETER_SD, deform_landmarks, deform_points, draw_parameters

ZERO = dict.fromkeys(PARAMETER_SD, 0.0)


@pytest.fixture(scope="module")
def base():
    return load_default_atlas()


def _frame(lm, p):
    return lm.to_frame(np.asarray(p, float)[None])[0]


def test_size_scale_moves_every_landmark_about_the_knee(base):
    lm = base.landmarks
    out = deform_landmarks(lm, {**ZERO, "size_scale": 0.1})
    for f in POINT_FIELDS:
        want = lm.knee_center + 1.1 * (getattr(lm, f) - lm.knee_center)
        assert np.allclose(getattr(out, f), want, atol=1e-9), f
    assert out.ml_width_mm == pytest.approx(1.1 * lm.ml_width_mm, rel=1e-12)
    assert out.ap_depth_mm == pytest.approx(1.1 * lm.ap_depth_mm, rel=1e-12)
    assert np.allclose(out.anatomic_axis_direction, lm.anatomic_axis_direction, atol=1e-12)
    # the hip moves (~40 mm): a ground truth left at the base landmarks is caught
    assert np.linalg.norm(out.hip_center - lm.hip_center) > 30.0


def test_distal_width_scales_the_condyles_and_leaves_the_hip(base):
    lm = base.landmarks
    out = deform_landmarks(lm, {**ZERO, "ml_scale": 0.08, "ap_ml_aspect": 0.05})
    fml = 1.08
    fap = fml * np.exp(0.05)
    for f in ("medial_epicondyle", "lateral_epicondyle", "medial_posterior_condyle",
              "lateral_posterior_condyle", "trochlear_groove", "intercondylar_notch"):
        u = _frame(lm, getattr(lm, f))
        assert u[2] < 40.0, f  # in the fully scaled distal zone
        assert np.allclose(_frame(lm, getattr(out, f)), [u[0] * fml, u[1] * fap, u[2]],
                           atol=1e-9), f
    assert np.allclose(out.hip_center, lm.hip_center, atol=1e-9)
    assert np.allclose(out.knee_center, lm.knee_center, atol=1e-9)
    assert out.ml_width_mm == pytest.approx(fml * lm.ml_width_mm, rel=1e-12)
    assert out.ap_depth_mm == pytest.approx(fap * lm.ap_depth_mm, rel=1e-12)
    assert out.epicondylar_width_mm == pytest.approx(fml * lm.epicondylar_width_mm, rel=0.05)


def test_bow_moves_the_shaft_anteriorly_and_torsion_keeps_the_axis(base):
    lm = base.landmarks
    H = np.linalg.norm(lm.hip_center - lm.knee_center)
    bowed = deform_landmarks(lm, {**ZERO, "anterior_bow_mm": 6.0})
    u = _frame(lm, lm.anatomic_axis_point)
    t = u[2] / H
    want = u + [0.0, 6.0 * 16 * t**2 * (1 - t) ** 2, 0.0]
    assert np.allclose(_frame(lm, bowed.anatomic_axis_point), want, atol=1e-9)
    assert np.allclose(bowed.hip_center, lm.hip_center, atol=1e-9)
    twisted = deform_landmarks(lm, {**ZERO, "torsion_deg": 10.0})
    # hip and knee centre lie on the twist axis; the distal femur (t < 0.15) does not turn
    for f in ("hip_center", "knee_center", "medial_epicondyle", "trochlear_groove"):
        assert np.allclose(getattr(twisted, f), getattr(lm, f), atol=1e-9), f


def test_every_landmark_moves_as_phi(base):
    lm = base.landmarks
    rng = np.random.default_rng(3)
    for _ in range(5):
        p = {k: 2.0 * v for k, v in draw_parameters(rng).items()}
        out = deform_landmarks(lm, p)
        moved = deform_points(np.array([getattr(lm, f) for f in POINT_FIELDS]), p, lm)
        for f, want in zip(POINT_FIELDS, moved, strict=True):
            assert np.allclose(getattr(out, f), want, atol=1e-9), f
        a0 = lm.anatomic_axis_point
        d = np.diff(deform_points(np.array([a0, a0 + 50 * lm.anatomic_axis_direction]), p,
                                  lm), axis=0)[0]
        assert np.allclose(out.anatomic_axis_direction, d / np.linalg.norm(d), atol=1e-9)
        assert out.side == lm.side and out.info.get("synthetic") is True


#: a deformation large enough that every detected landmark used below moves > 3 mm
STRONG = {**ZERO, "size_scale": 0.09, "ml_scale": 0.08, "ap_ml_aspect": 0.06,
          "anterior_bow_mm": 6.0}


def test_landmarks_detected_on_the_deformed_bone_match_the_ground_truth(base):
    """Detection on phi(bone) agrees with phi(detection on bone) to 0.5 mm (measured: <= 0.3
    mm for these landmarks, while phi moves them 7-36 mm)."""
    from kneenav.anatomy import detect_landmarks
    from kneenav.surface import Surface

    surf = base.surface
    lm = detect_landmarks(surf, side="right")
    deformed = Surface(deform_points(surf.vertices, STRONG, lm), surf.faces, name="deformed")
    truth = deform_landmarks(lm, STRONG)
    found = detect_landmarks(deformed, side="right")
    for f in ("hip_center", "medial_epicondyle", "lateral_epicondyle",
              "medial_posterior_condyle", "lateral_posterior_condyle", "trochlear_groove"):
        moved = np.linalg.norm(getattr(truth, f) - getattr(lm, f))
        err = np.linalg.norm(getattr(found, f) - getattr(truth, f))
        assert moved > 3.0, f
        assert err < 0.5, (f, err, moved)
    assert found.ml_width_mm == pytest.approx(truth.ml_width_mm, abs=0.5)
    assert found.ap_depth_mm == pytest.approx(truth.ap_depth_mm, abs=1.0)
    assert abs(truth.ml_width_mm - lm.ml_width_mm) > 5.0
    assert abs(truth.ap_depth_mm - lm.ap_depth_mm) > 5.0
