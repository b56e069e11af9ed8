"""The virtual fracture simulator: closed pieces, no interpenetration, exact truth."""

import json

import numpy as np
import pytest
from conftest import femur_path

from kneenav import Surface
from kneenav.anatomy.detection import detect_landmarks
from kneenav.errors import KneenavError
from kneenav.fracture.collision import overlaps
from kneenav.fracture.decompose import DOF, Malalignment, decompose, recentre
from kneenav.fracture.leg_length import mesh_volume_mm3
from kneenav.fracture.simulate import MIN_VISIBLE_MM, load_case, simulate_fracture
from kneenav.transforms import apply, invert


@pytest.fixture(scope="module")
def femur():
    s = Surface.load(femur_path("MC22_femur_r.ply"))
    return s, detect_landmarks(s)


def test_pieces_closed_disjoint_and_truth_exact(femur, tmp_path):
    s, lm = femur
    case = simulate_fracture(s, lm, np.random.default_rng(1), comminution_pieces=2)
    t = case.truth
    pieces = [case.proximal, case.distal, *case.comminution]
    assert all(p.is_watertight for p in pieces) and len(case.comminution) == 2
    for i, a in enumerate(pieces):
        for b in pieces[i + 1:]:
            assert not overlaps(a, b)
    # undoing the true displacement puts the distal fragment's bone surface back on the femur
    D = np.asarray(t["distal_displacement_mesh"])
    back = apply(invert(D), case.distal.vertices)
    d = np.abs(s.signed_distance(back))
    assert np.median(d) < 1e-6
    # the six DOF are the decomposition of that displacement in the case's frame
    F = np.asarray(t["frame_to_mesh"])
    m = decompose(invert(F) @ D @ F, "right")
    for k in DOF:
        assert getattr(m, k) == pytest.approx(t[k], abs=1e-9)
    np.testing.assert_allclose(F[:3, 3], t["origin"])
    # every Table I range respected
    assert 0.8 <= abs(t["x_mm"]) <= 68.6 and 3.5 <= abs(t["rotation_deg"]) <= 83.0
    # comminution volume ~ gap x shaft section
    assert mesh_volume_mm3(list(case.comminution)) > 0.5 * t["gap_mm"] * 200
    # saved and read back
    case.save(tmp_path / "c", fmt="stl")
    p, dd, comm, truth = load_case(tmp_path / "c")
    assert len(comm) == 2 and truth["gap_mm"] == t["gap_mm"]
    assert json.loads((tmp_path / "c" / "truth.json").read_text())["side"] == "right"
    np.testing.assert_allclose(p.bounds, case.proximal.bounds, atol=1e-4)


def test_given_malalignment_and_field_of_view(femur):
    s, lm = femur
    m = Malalignment(5.0, -3.0, 2.0, 4.0, -6.0, 20.0)
    case = simulate_fracture(s, lm, np.random.default_rng(2), gap_mm=20.0, oblique_deg=0.0,
                             malalignment=m, fov_mm=305.0)
    for k in DOF:
        assert case.truth[k] == pytest.approx(getattr(m, k), abs=1e-9)
    vis = case.truth["visible_length_mm"]
    assert min(vis.values()) >= MIN_VISIBLE_MM
    assert vis["proximal"] + vis["distal"] + 20.0 <= 305.0 + 30.0  # tilts lengthen a little
    F = np.asarray(case.truth["frame_to_mesh"])
    D = invert(F) @ np.asarray(case.truth["distal_displacement_mesh"]) @ F
    np.testing.assert_allclose(recentre(D, [0, 0, 0]), D)


def test_errors(femur):
    s, lm = femur
    rng = np.random.default_rng(0)
    with pytest.raises(KneenavError, match="gap_mm"):
        simulate_fracture(s, lm, rng, gap_mm=3.0)
    with pytest.raises(KneenavError, match="comminution_pieces"):
        simulate_fracture(s, lm, rng, comminution_pieces=5)
    with pytest.raises(KneenavError, match="fov_mm"):
        simulate_fracture(s, lm, rng, fov_mm=100.0)
    with pytest.raises(KneenavError, match="oblique"):
        simulate_fracture(s, lm, rng, oblique_deg=80.0)
    with pytest.raises(KneenavError, match="Surface"):
        simulate_fracture(s.mesh, lm, rng)
    with pytest.raises(KneenavError, match="interpenetrate"):
        simulate_fracture(s, lm, rng, gap_mm=8.0, oblique_deg=0.0,
                          malalignment=Malalignment(0, 0, 30.0, 0, 0, 10.0))
    with pytest.raises(KneenavError, match="no .*proximal"):
        load_case(s.name)


def test_a_field_of_view_edge_trimesh_cannot_cap_moves_a_little(femur):
    # regression (fracture study, seed 1, MC22 right configuration 2): the scan's upper
    # edge cut the proximal fragment where trimesh's cap left it open, and the study stopped
    from kneenav.fracture.study import CONFIGURATIONS

    s, lm = femur
    (g0, g1), (o0, o1), pieces, fov = CONFIGURATIONS[2]
    rng = np.random.default_rng([1, 2, sum(map(ord, "MC22_femur_r"))])
    case = simulate_fracture(s, lm, rng, gap_mm=rng.uniform(g0, g1),
                             oblique_deg=rng.uniform(o0, o1), comminution_pieces=pieces,
                             fov_mm=fov)
    assert case.proximal.is_watertight and case.distal.is_watertight
    vis = case.truth["visible_length_mm"]
    assert min(vis.values()) >= MIN_VISIBLE_MM
    assert vis["proximal"] + vis["distal"] + case.truth["gap_mm"] <= fov + 30.0


def test_a_field_of_view_edge_that_misses_the_bone_is_still_an_error():
    import trimesh

    from kneenav.fracture.simulate import FOV_NUDGE_MM, _fov_cut

    box = trimesh.creation.box(extents=(10.0, 10.0, 50.0))
    kept = _fov_cut(box, 10.0, 1.0)  # the part above z = 10 (or within the nudges of it)
    assert kept.is_watertight and abs(kept.bounds[0, 2] - 10.0) <= max(FOV_NUDGE_MM)
    with pytest.raises(KneenavError, match="no closed piece"):
        _fov_cut(box, 40.0, 1.0)  # nothing above: every nudge misses too


def test_a_comminution_split_trimesh_cannot_cap_is_drawn_again(monkeypatch):
    # regression (fracture study, seed 1, S03 configuration 2, on a fresh install): a split
    # plane through the comminution left a non-manifold cap and the study stopped
    import trimesh

    import kneenav.fracture.simulate as sim

    segment = trimesh.creation.cylinder(radius=12.0, height=30.0, sections=48)
    real, calls = sim.cut, []

    def first_cap_fails(mesh, point, normal):
        calls.append(point)
        if len(calls) == 1:
            raise KneenavError("cutting the bone left no closed piece: the cut plane misses "
                               "the bone or the mesh is not closed")
        return real(mesh, point, normal)

    monkeypatch.setattr(sim, "cut", first_cap_fails)
    pieces = sim._split(segment, 3, np.random.default_rng(0))
    assert len(pieces) == 3 and all(p.is_watertight for p in pieces)
    assert sum(p.volume for p in pieces) == pytest.approx(segment.volume, rel=1e-6)
    assert len(calls) == 5  # the failed plane, then two cuts for each of the two splits
    assert not np.allclose(calls[0], calls[1])  # another plane, not the same one again


def test_a_comminution_that_no_plane_splits_closed_is_an_error(monkeypatch):
    import trimesh

    import kneenav.fracture.simulate as sim

    def never(mesh, point, normal):
        raise KneenavError("cutting the bone left no closed piece")

    monkeypatch.setattr(sim, "cut", never)
    with pytest.raises(KneenavError, match="no closed piece"):
        sim._split(trimesh.creation.box(extents=(20.0, 20.0, 30.0)), 2,
                   np.random.default_rng(0))
