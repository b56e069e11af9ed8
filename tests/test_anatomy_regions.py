"""The distal condyle digitization regions (EXTRA_REGIONS): selectable by name, on the
right condyle, facing distally, the same on a left femur, and not in the published default."""

from __future__ import annotations

import numpy as np
import pytest

from kneenav import KneenavError
from kneenav.anatomy.mirror import mirror
from kneenav.anatomy.regions import (
    ALL_REGIONS,
    EXTRA_REGIONS,
    REGIONS,
    digitization_points,
    region_areas,
    region_face_mask,
)
from kneenav.navigation import demo as sim

DISTAL = ("distal_medial_condyle", "distal_lateral_condyle")


@pytest.fixture(scope="module")
def atlas():
    return sim.demo_atlas()


def test_distal_regions_are_extra_not_default():
    assert EXTRA_REGIONS == DISTAL
    assert not set(DISTAL) & set(ALL_REGIONS)
    assert REGIONS == ALL_REGIONS + EXTRA_REGIONS
    assert len(ALL_REGIONS) == 6  # the published protocol is unchanged


def test_distal_regions_lie_on_the_distal_condyles(atlas):
    s, lm = atlas.surface, atlas.landmarks
    areas = region_areas(s, lm, DISTAL)
    assert all(a > 300 for a in areas.values()), areas
    P, lab = digitization_points(s, lm, DISTAL, n=400, rng=np.random.default_rng(0),
                                 return_labels=True)
    assert P.shape == (400, 3) and set(lab) == set(DISTAL)
    assert s.closest(P).distances.max() < 1e-6
    Q = lm.to_frame(P)
    u = Q[:, 0] * lm.side_sign
    med, lat = lab == "distal_medial_condyle", lab == "distal_lateral_condyle"
    # (face centroids obey the bounds; sampled points may overhang by part of a face)
    assert (u[med] <= -3).all() and (u[lat] >= 3).all()
    assert (Q[:, 2] <= 2).all() and (Q[:, 1] >= -22).all() and (Q[:, 1] <= 12).all()
    # below the posterior condyles' level: the most distal bone
    assert np.median(Q[:, 2]) < -10
    # outward normals face distally (-mechanical axis)
    for r in DISTAL:
        m = region_face_mask(s, lm, r)
        assert (s.face_normals[m] @ -lm.mechanical_axis).mean() > 0.8, r
    # disjoint from every default region
    for r in DISTAL:
        for o in ALL_REGIONS:
            assert not (region_face_mask(s, lm, r) & region_face_mask(s, lm, o)).any(), (r, o)


def test_distal_regions_mean_the_same_on_a_left_femur(atlas):
    s, lm = atlas.surface, atlas.landmarks
    ms, mlm, _ = mirror(s, lm)
    assert mlm.side == "left"
    for r in DISTAL:
        a, b = region_face_mask(s, lm, r), region_face_mask(ms, mlm, r)
        assert abs(int(a.sum()) - int(b.sum())) <= 0.02 * a.sum() + 2, r
        # the same faces: medial stays medial after mirroring
        assert (a & b).sum() >= 0.98 * a.sum(), r


def test_unknown_region_names_the_choices(atlas):
    with pytest.raises(KneenavError, match="distal_lateral_condyle"):
        region_face_mask(atlas.surface, atlas.landmarks, "distal_condyle")
