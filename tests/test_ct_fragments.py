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


def _fused_wedge(seed: int = 0, tilt_deg: float = 14.0, h: float = 0.8, ss: int = 4):
    """Three 4 mm plates of cortex (0.8 mm voxels, 0.5 mm blur, 20 HU noise): A and B 2 mm
    apart, and a wedge W beside A whose face is tilted by ``tilt_deg`` from A's end face,
    so the two touch along a 16 mm line and open by tan(tilt) per mm away from it (case 11
    of the study: a wedge whose face touches a main fragment's, 20 voxels in contact)."""
    lo, hi = np.array([-3.0, -3.0, -9.0]), np.array([38.0, 19.0, 7.0])
    n = np.ceil((hi - lo) / h).astype(int)
    ax = [lo[a] + h / ss * (np.arange(n[a] * ss) + 0.5) for a in range(3)]
    X, Y, Z = np.meshgrid(*ax, indexing="ij")

    def box(a, lo_, hi_):
        return (a >= lo_) & (a < hi_)

    face = 24.0 + np.tan(np.radians(tilt_deg)) * Z
    pieces = (box(X, 0, 24) & box(Y, 0, 16) & box(Z, 0, 4),
              box(X, 0, 24) & box(Y, 0, 16) & box(Z, -6, -2),
              box(X, face, face + 8) & box(Y, 0, 16) & box(Z, 0, 4))

    def down(m):  # partial volume: the share of each voxel's sub-samples
        return m.reshape(n[0], ss, n[1], ss, n[2], ss).mean((1, 3, 5))

    occ = np.stack([down(p) for p in pieces])
    truth = np.where(occ.max(0) >= 0.5, occ.argmax(0) + 1, 0)
    hu = ndimage.gaussian_filter(40.0 + 1460.0 * occ.sum(0), 0.5 / h)
    hu += np.random.default_rng(seed).normal(0.0, 20.0, hu.shape)
    spacing, origin = (h, h, h), tuple(lo)
    return (Volume(hu.T.astype(np.float32), spacing, origin),
            Volume(truth.T.astype(np.int16), spacing, origin))


def test_a_wedge_fused_to_a_main_fragment_is_split_off():
    ct, truth = _fused_wedge()  # measured: the same with noise seeds 0-3 at 13 and 14 deg
    # the wedge touches A where the crack is thinner than a voxel: the opening and the
    # threshold search keep it fused (the study's case 11 before the split of fused seeds)
    fused = identify_fragments(ct, method=SplitComponents(fused_openings_mm=()),
                               min_volume_mm3=100)
    assert len(fused.main) == 2
    fr = identify_fragments(ct, min_volume_mm3=100)
    assert len(fr.main) == 3
    assert _agreement(ct, fr, truth) >= 0.99
    # the wedge (the smallest) is W, whole: >= 99% of W's bone voxels carry its label
    got = fr.labels.array[(truth.array == 3) & (fr.labels.array > 0)]
    assert np.mean(got == 3) > 0.99
    # a piece splits off only near another seed (a wedge lies in the fracture; the ends of
    # a whole femur come apart first): W is 2 mm from B
    far = identify_fragments(ct, method=SplitComponents(fused_reach_mm=1.5), min_volume_mm3=100)
    assert len(far.main) == 2


def test_a_seed_that_crumbles_is_not_split():
    """A block mottled by 300 HU of noise crumbles when opened harder (pieces above 10 mm^3
    split off it once fused_keep and fused_cover are off); by default it stays one seed: a split
    needs the seed to keep fused_keep of its voxels (the study's false splits kept <= 45%,
    case 11's wedge came off at 80%)."""
    a = np.full((20, 20, 28), 40.0, np.float32)
    a[3:17, 3:17, 3:17] = 1500.0
    a = ndimage.gaussian_filter(a, 0.5) + np.random.default_rng(1).normal(0.0, 300.0, a.shape)
    a[:, :, 17:] = 40.0
    a[3:17, 3:17, 20:25] = 1500.0  # a second fragment beside it
    ct = Volume(a.astype(np.float32), (1.0, 1.0, 1.0))
    lab = ndimage.label(ndimage.binary_opening(a >= 700))[0]
    seeds = np.zeros(lab.shape, np.int32)
    seeds[lab == lab[10, 10, 10]], seeds[lab == lab[10, 10, 22]] = 1, 2
    loose = SplitComponents(fused_keep=0.0, fused_cover=0.0)
    assert loose.split_fused(ct, seeds, 700.0, 10.0).max() >= 3
    assert SplitComponents().split_fused(ct, seeds, 700.0, 10.0).max() == 2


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
    with pytest.raises(KneenavError, match="fused_keep"):
        SplitComponents(fused_keep=1.5)
    with pytest.raises(KneenavError, match="no voxel reaches"):
        identify_fragments(Volume(np.zeros((4, 4, 4), np.float32), (1, 1, 1)))
