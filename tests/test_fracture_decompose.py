"""Signed clinical DOF of the distal fragment: round trip, signs on constructed cases, sides."""

import numpy as np
import pytest

from kneenav.errors import KneenavError
from kneenav.fracture.decompose import (
    DOF,
    Malalignment,
    decompose,
    displacement,
    recentre,
    side_sign,
)
from kneenav.transforms import apply, rotation_about_axis


def _m(**kw):
    base = dict.fromkeys(DOF, 0.0)
    base.update(kw)
    return Malalignment(**base)


@pytest.mark.parametrize("side", ["left", "right"])
def test_round_trip(side):
    rng = np.random.default_rng(3)
    for _ in range(50):
        m = Malalignment(*rng.uniform(-60, 60, 3), *rng.uniform(-80, 80, 3))
        back = decompose(displacement(m, side), side)
        for k in DOF:
            assert getattr(back, k) == pytest.approx(getattr(m, k), abs=1e-9)


@pytest.mark.parametrize("side", ["left", "right"])
def test_signs_on_constructed_cases(side):
    s = side_sign(side)
    lateral = np.array([s, 0.0, 0.0])  # frame x points to the patient's right
    distal_end = np.array([0.0, 0.0, -100.0])
    anterior = np.array([0.0, 10.0, 0.0])
    # distal end swung medially about the anterior axis: varus
    for ang in (7.0, -4.0):
        D = rotation_about_axis([0, 1, 0], ang * s)
        moved = apply(D, distal_end[None])[0]
        assert np.sign(moved @ -lateral) == np.sign(ang)
        assert decompose(D, side).varus_valgus_deg == pytest.approx(ang)
    # distal end moved anterior: extension
    D = rotation_about_axis([1, 0, 0], 6.0)
    assert apply(D, distal_end[None])[0][1] > 0
    assert decompose(D, side).flexion_extension_deg == pytest.approx(6.0)
    # anterior side turned lateral: external rotation
    D = rotation_about_axis([0, 0, 1], -20.0 * s)
    assert apply(D, anterior[None])[0] @ lateral > 0
    assert decompose(D, side).rotation_deg == pytest.approx(20.0)
    # lateral / anterior / proximal translations
    D = np.eye(4)
    D[:3, 3] = lateral * 5 + [0, -3, 2]
    m = decompose(D, side)
    assert (m.x_mm, m.y_mm, m.z_mm) == pytest.approx((5, -3, 2))


def test_mirror_keeps_clinical_meaning():
    rng = np.random.default_rng(8)
    M = np.diag([-1.0, 1, 1, 1])  # sagittal mirror in frame coordinates
    for _ in range(10):
        m = Malalignment(*rng.uniform(-30, 30, 3), *rng.uniform(-40, 40, 3))
        D_left = M @ displacement(m, "right") @ M
        back = decompose(D_left, "left")
        for k in DOF:
            assert getattr(back, k) == pytest.approx(getattr(m, k), abs=1e-9)


def test_recentre_moves_only_the_translation():
    D = displacement(_m(flexion_extension_deg=10, rotation_deg=30, x_mm=2), "right")
    o = np.array([3.0, -4.0, 50.0])
    Do = recentre(D, o)
    np.testing.assert_allclose(Do[:3, :3], D[:3, :3])
    np.testing.assert_allclose(Do[:3, 3], apply(D, o[None])[0] - o)
    np.testing.assert_allclose(recentre(Do, -o), D, atol=1e-12)


def test_errors():
    with pytest.raises(KneenavError, match="side"):
        decompose(np.eye(4), "up")
    S = np.diag([1.1, 1, 1, 1])
    with pytest.raises(KneenavError, match="rigid"):
        decompose(S, "right")
    with pytest.raises(KneenavError, match="missing"):
        Malalignment.from_dict({"x_mm": 1})
    with pytest.raises(KneenavError, match="finite"):
        Malalignment.from_dict({**dict.fromkeys(DOF, 0.0), "x_mm": float("nan")})
    a = _m(x_mm=3.0, rotation_deg=-2.0)
    assert a.minus(_m(x_mm=1.0))["x_mm"] == 2.0
    assert Malalignment.from_dict(a.as_dict()) == a
