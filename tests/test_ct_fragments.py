"""Fragment identification: the paper's slice sweep and split components, touching pieces."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import femur_path
from scipy import ndimage

from kneenav import KneenavError, Surface
from kneenav.ct import bone_surface
from kneenav.ct.fragments import (
    SliceSweep,
    SplitComponents,
    identify_fragments,
    label_agreement,
)
from kneenav.volume import Volume


def _two_blocks(bridge: bool, gap_hu: float = 40.0):
    """Two bone blocks stacked along z, 1 voxel apart, optionally joined by a thin bridge."""
    a = np.full((40, 24, 24), 40.0, np.float32)
    truth = np.zeros(a.shape, np.int16)
    a[4:20, 4:20, 4:20], truth[4:20, 4:20, 4:20] = 1500.0, 1
    a[21:30, 4:20, 4:20], truth[21:30, 4:20, 4:20] = 1500.0, 2
    a[20, 4:20, 4:20] = gap_hu
    if bridge:
        a[20, 10:12, 10:12] = 1500.0
    a = ndimage.gaussian_filter(a, 0.5)
    return Volume(a, (1.0, 1.0, 1.0)), Volume(truth, (1.0, 1.0, 1.0))


def _agreement(ct, fr, truth):
    bs = bone_surface(ct, 700)
    return label_agreement(bs.mesh.vertices, fr.labels, truth)


@pytest.mark.parametrize("method", [SliceSweep(), SplitComponents()], ids=["sweep", "split"])
def test_separate_fragments(method):
    ct, truth = _two_blocks(bridge=False)
    fr = identify_fragments(ct, method=method, min_volume_mm3=100)
    assert len(fr.main) == 2
    assert fr.volumes_mm3[0] > fr.volumes_mm3[1]  # ordered by volume
    assert _agreement(ct, fr, truth) > 0.99


def test_touching_fragments_are_split_by_the_opening():
    ct, truth = _two_blocks(bridge=True)
    sweep = identify_fragments(ct, method=SliceSweep(), min_volume_mm3=100)
    assert len(sweep.main) == 1  # the published sweep merges pieces that touch
    fr = identify_fragments(ct, min_volume_mm3=100)
    assert len(fr.main) == 2
    assert _agreement(ct, fr, truth) > 0.99


def test_a_crack_darker_than_cortex_splits_by_raising_the_threshold():
    ct, truth = _two_blocks(bridge=False, gap_hu=900.0)  # partial-volume crack
    fr = identify_fragments(ct, method=SplitComponents(opening_mm=0.0), min_volume_mm3=100)
    assert len(fr.main) == 2
    # the border follows the crack: every truth voxel of the lower block in one fragment
    t, p = truth.array, fr.labels.array
    for lab in (1, 2):
        vals, counts = np.unique(p[t == lab], return_counts=True)
        assert counts.max() / counts.sum() > 0.99 and vals[np.argmax(counts)] > 0


def test_small_fragments_are_flagged():
    ct, _ = _two_blocks(bridge=False)
    a = ct.array.copy()
    a[34:37, 10:13, 10:13] = 1500.0  # a 27 mm^3 flake
    fr = identify_fragments(Volume(a, ct.spacing), min_volume_mm3=100)
    assert fr.small[-1] and fr.volumes_mm3[-1] < 100
    assert len(fr.main) == 2 and len(fr.volumes_mm3) == 3


@pytest.fixture(scope="module")
def femur():
    from kneenav.anatomy import detect_landmarks

    s = Surface.load(femur_path("LHDL_CT_femur_r.ply"))
    return s, detect_landmarks(s)


@pytest.mark.parametrize("fracture, displacement, seed, n",
                         [("transverse", "small", 9, 2), ("wedge", "large", 5, 3)])
def test_synthetic_fractures(femur, fracture, displacement, seed, n):
    from kneenav.ct.simulate import simulate_fracture

    s, lm = femur
    case = simulate_fracture(s, fracture, displacement, rng=np.random.default_rng(seed),
                             voxel_mm=1.0, crop_mm=30, landmarks=lm)
    fr = identify_fragments(case.ct)
    assert len(fr.main) == n
    assert _agreement(case.ct, fr, case.labels) >= 0.99


def test_errors():
    with pytest.raises(KneenavError, match="radius_mm"):
        SliceSweep(radius_mm=0)
    with pytest.raises(KneenavError, match="opening_mm"):
        SplitComponents(opening_mm=-1)
    with pytest.raises(KneenavError, match="no voxel reaches"):
        identify_fragments(Volume(np.zeros((4, 4, 4), np.float32), (1, 1, 1)))
