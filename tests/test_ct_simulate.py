"""Synthetic fractured CT: the truth is consistent with the scan, pieces never overlap."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import femur_path

from kneenav import KneenavError, Surface
from kneenav.ct.simulate import DISPLACEMENTS, simulate_fracture
from kneenav.transforms import apply, rotation_angle_deg


@pytest.fixture(scope="module")
def femur():
    from kneenav.anatomy import detect_landmarks

    s = Surface.load(femur_path("MC22_femur_r.ply"))
    return s, detect_landmarks(s)


@pytest.fixture(scope="module", params=[("oblique", "small", 1), ("wedge", "large", 2)])
def case(request, femur):
    s, lm = femur
    fracture, disp, seed = request.param
    return simulate_fracture(s, fracture, disp, rng=np.random.default_rng(seed), voxel_mm=1.2,
                             crop_mm=30, landmarks=lm)


def _centres(case, label):
    k, j, i = np.nonzero(case.labels.array == label)
    return apply(case.ct.ijk_to_lps, np.stack([i, j, k], 1).astype(float))


def test_truth_reduces_the_distal_fragment_into_the_bone(case, femur):
    s, _ = femur
    h = case.ct.spacing[0]
    distal = _centres(case, 2)
    reduced = apply(case.reduction, distal)
    d = s.signed_distance(reduced)
    assert np.mean(d < 0.5 * h) > 0.99
    # ... on the distal side of the (rough) cut, up to the partial-volume half voxel
    assert np.mean(case.cuts[0].side(reduced) < 0.5 * h) > 0.99
    # the proximal fragment was not moved
    prox = _centres(case, 1)
    assert np.mean(s.signed_distance(prox) < 0.5 * h) > 0.99
    assert np.mean(case.cuts[0].side(prox) > -0.5 * h) > 0.99


def test_displacement_within_its_class(case):
    t_max, r_max = DISPLACEMENTS[case.displacement]
    assert case.info["translation_mm"] <= t_max + 1e-9
    assert 0 < rotation_angle_deg(case.reduction) <= r_max + 1e-9
    assert case.info["rotation_deg"] == pytest.approx(rotation_angle_deg(case.reduction))


def test_labels_and_tissues(case):
    labels = set(np.unique(case.labels.array).tolist())
    assert labels == ({0, 1, 2, 3} if case.fracture == "wedge" else {0, 1, 2})
    ct = case.ct.array
    assert ct.dtype == np.int16
    bone = case.labels.array > 0
    assert 1200 <= np.percentile(ct[bone], 95) <= 1800  # cortical shell
    assert abs(np.median(ct[~bone & (ct > -500)]) - 40) < 20  # soft tissue


def test_truth_json(case):
    d = case.truth_dict()
    assert np.allclose(d["transform"], case.reduction)
    assert "scanned pose to its reduced pose" in d["convention"]
    assert len(d["cuts"]) == (2 if case.fracture == "wedge" else 1)
    assert all(1.0 <= c["relief_amplitude_mm"] <= 3.0 for c in d["cuts"])


def test_faces_are_rough():
    rng = np.random.default_rng(0)
    from kneenav.ct.simulate import Cut

    cut = Cut.random(np.zeros(3), [0, 0, 1.0], 2.0, rng)
    g = np.linspace(-15, 15, 61)
    X = np.stack(np.meshgrid(g, g, [0.0], indexing="ij"), -1).reshape(-1, 3)
    r = cut.relief(X)
    assert np.ptp(r) > 1.0 and np.abs(r).max() <= 2.0 + 1e-9


@pytest.mark.parametrize("kw, match", [(dict(fracture="spiral"), "unknown fracture"),
                                       (dict(displacement="huge"), "small or large"),
                                       (dict(voxel_mm=0.0), "voxel_mm"),
                                       (dict(noise_hu=float("nan")), "noise_hu .* got nan"),
                                       (dict(crop_mm=0.0), "crop_mm"),
                                       (dict(crop_mm=-5.0), "crop_mm .* got -5.0")])
def test_bad_options(femur, kw, match):
    s, lm = femur
    with pytest.raises(KneenavError, match=match):
        simulate_fracture(s, rng=np.random.default_rng(0), landmarks=lm,
                          **{"fracture": "oblique", **kw})
