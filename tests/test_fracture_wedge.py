"""Wedge (butterfly) fractures: the three-fragment assembly on truth, rejections, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from conftest import femur_path

from kneenav import KneenavError, Surface
from kneenav.fracture.assembly import merge_faces, shaft_axis, wedge_faces
from kneenav.fracture.fracture_fit import FractureSurface
from kneenav.fracture.reduction import reduce_fracture, reduction_errors
from kneenav.fracture.robot import patient_frame
from kneenav.transforms import apply, rotation_about_axis


def _angle(a, b) -> float:
    return float(np.degrees(np.arccos(min(1.0, abs(np.dot(a, b))))))


def test_shaft_axis_of_a_short_wide_tube():
    """A 20 mm stub of a 28 mm tube: its vertices' principal axis lies across it; from that
    and a guess 25 deg off (the other fragment's axis), the cortex's normals give the shaft."""
    tube = trimesh.creation.annulus(r_min=7.0, r_max=14.0, height=20.0, sections=64)
    tube = tube.subdivide_to_size(1.0)
    R = rotation_about_axis([1.0, 2.0, 0.5], 37.0)
    tube.apply_transform(R)
    true = R[:3, :3] @ [0, 0, 1.0]
    V = tube.vertices - tube.vertices.mean(axis=0)
    pca = np.linalg.svd(V, full_matrices=False)[2][0]
    assert _angle(pca, true) > 80  # the principal axis is wrong here
    guess = rotation_about_axis(pca, 25.0)[:3, :3] @ true
    assert _angle(shaft_axis(tube, [pca, guess]), true) < 0.5


def test_wedge_faces_and_their_errors():
    box = trimesh.creation.box([10.0, 10.0, 4.0])
    up, down = wedge_faces(box.subdivide().subdivide().subdivide(), [0, 0, 1.0])
    assert np.allclose(up.points[:, 2], 2.0) and np.allclose(down.points[:, 2], -2.0)
    np.testing.assert_allclose(up.axis, [0, 0, 1.0])
    with pytest.raises(KneenavError, match="no proximal-facing fracture surface"):
        wedge_faces(box, [0, 0, 1.0])  # 2 triangles a face: too small to register
    merged = merge_faces(up, down, rotation_about_axis([1.0, 0, 0], 180.0))
    assert len(merged.points) == len(up.points) + len(down.points)
    np.testing.assert_allclose(merged.points[len(up.points):, 2], 2.0, atol=1e-9)
    assert (merged.normals[len(up.points):, 2] > 0.5).all()  # turned with the face
    assert merged.surface.closest([[0, 0, 5.0]]).distances[0] == pytest.approx(3.0)


@pytest.fixture(scope="module")
def case():
    from kneenav.anatomy import detect_landmarks
    from kneenav.ct.fragments import identify_fragments
    from kneenav.ct.simulate import simulate_fracture

    s = Surface.load(femur_path("LHDL_CT_femur_r.ply"))
    c = simulate_fracture(s, "wedge", "large", rng=np.random.default_rng(5), voxel_mm=1.0,
                          crop_mm=30, landmarks=detect_landmarks(s))
    return c, identify_fragments(c.ct)


@pytest.fixture(scope="module")
def reduction(case):
    c, fr = case
    return reduce_fracture(c.ct, fragments=fr)


def test_a_wedge_fracture_is_reduced_on_truth(case, reduction):
    c, fr = case
    r = reduction
    assert len(fr.main) == 3 and r.wedge is not None and r.wedge.label == fr.main[2]
    e_mm, e_deg = reduction_errors(r.transform, c.reduction, r.distal_points)
    w_mm, w_deg = reduction_errors(r.wedge.transform, np.asarray(c.info["wedge_reduction"]),
                                   r.wedge.points)
    # measured: distal 0.23 mm, 0.38 deg; wedge 0.16 mm, 0.17 deg (two largest fragments
    # alone: 0.7-30 mm, 3-130 deg off on the study's wedge cases)
    assert e_mm < 1.0 and e_deg < 1.0 and w_mm < 1.0 and w_deg < 1.0
    assert r.accepted, r.verdict.summary()
    assert set(r.contacts) == {"proximal-distal", "proximal-wedge", "distal-wedge"}
    assert r.wedge.proximal_meeting > 0.8 and r.wedge.distal_meeting > 0.8
    d = json.loads(json.dumps(r.to_dict()))
    np.testing.assert_allclose(d["wedge"]["transform"], r.wedge.transform)
    assert "wedge fragment" in d["wedge"]["convention"] and set(d["contacts"]) == set(r.contacts)
    np.testing.assert_allclose(
        r.wedge_robot.transform(patient_frame(r.wedge.points.mean(axis=0))), r.wedge.transform,
        atol=1e-9)


def _mirrored_wedge(c, shift_vox: int = 3) -> np.ndarray:
    """The CT with its wedge turned upside down (mirrored along the shaft) and pushed 3
    voxels further out: a wedge that fits neither main fragment."""
    a0, m = c.ct.array, c.labels.array == 3
    idx = np.argwhere(m)  # (k, j, i)
    r = idx.mean(axis=0) - np.argwhere(c.labels.array == 1).mean(axis=0)
    r[0] = 0
    k = int(np.argmax(np.abs(r)))
    lo, hi = idx.min(0), idx.max(0) + 1
    sub = a0[tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))][::-1].copy()
    msub = m[tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))][::-1]
    lo[k] += int(np.sign(r[k])) * shift_vox
    hi[k] += int(np.sign(r[k])) * shift_vox
    a = a0.copy()
    a[m] = 40
    box = tuple(slice(x, y) for x, y in zip(lo, hi, strict=True))
    reg = a[box]
    reg[msub] = sub[msub]
    a[box] = reg
    return a


def test_a_wrong_wedge_is_rejected_not_planned(case):
    c, _ = case
    r = reduce_fracture(c.ct.with_array(_mirrored_wedge(c)))
    assert r.wedge is not None  # still three main fragments
    assert not r.accepted
    assert any("wedge" in s for s in r.verdict.reasons), r.verdict.reasons


def test_a_wedge_removed_from_the_scan_is_rejected(case):
    c, _ = case
    a = c.ct.array.copy()
    a[c.labels.array == 3] = 40
    r = reduce_fracture(c.ct.with_array(a))
    assert r.wedge is None and not r.accepted, r.verdict.summary()


def test_four_main_fragments_are_refused(case):
    from dataclasses import replace

    c, fr = case
    lab = fr.labels.array.copy()
    prox = lab == 1
    k = np.argwhere(prox)[:, 0]
    lab[prox & (np.arange(lab.shape[0])[:, None, None] > np.median(k))] = 4
    vols = fr.volumes_mm3 + (float((lab == 4).sum()),)
    four = replace(fr, labels=fr.labels.with_array(lab), volumes_mm3=vols,
                   small=(False,) * 4)
    with pytest.raises(KneenavError, match="4 main fragments .*comminuted") as e:
        reduce_fracture(c.ct, fragments=four)
    # the message tells a command-line user it is the planner's limit and what to try
    assert "limit of the planner, not a mistake" in str(e.value)
    assert "--threshold" in str(e.value)


def test_cli_writes_the_wedge(case, reduction, tmp_path, capsys, monkeypatch):
    """What ``kneenav ct reduce`` writes for a wedge; the plan is the fixture's (the same CT;
    reduce_fracture itself is tested above), so the CLI's files are checked in ~1 s."""
    import kneenav.fracture.reduction as reduction_module
    from kneenav.cli import main
    from kneenav.volume import write_volume

    monkeypatch.setattr(reduction_module, "reduce_fracture", lambda *a, **k: reduction)
    c, _ = case
    write_volume(c.ct, tmp_path / "ct.nii.gz")
    (tmp_path / "truth.json").write_text(json.dumps(c.truth_dict()))
    out = tmp_path / "plan"
    rc = main(["ct", "reduce", str(tmp_path / "ct.nii.gz"), "--truth",
               str(tmp_path / "truth.json"), "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "wedge error vs truth" in text and "wedge (fragment 3)" in text
    for name in ("wedge_scanned.stl", "wedge_reduced.stl", "before_after.png"):
        assert (out / name).stat().st_size > 0
    d = json.loads((out / "reduction.json").read_text())
    W = np.asarray(d["wedge"]["transform"])
    reduced = trimesh.load(out / "wedge_reduced.stl")
    scanned = trimesh.load(out / "wedge_scanned.stl")
    np.testing.assert_allclose(apply(W, scanned.vertices), reduced.vertices, atol=1e-3)
    assert {"alpha", "tx"} <= set(d["wedge"]["robot"])
    from test_ct_cli import _rebuild

    np.testing.assert_allclose(_rebuild(d["wedge"]["robot"]), W, atol=1e-6)
    # the wedge's ITK file, the same convention as the distal's (resampling direction)
    import SimpleITK as sitk

    tf = sitk.ReadTransform(str(out / "wedge_reduction.tfm"))
    p = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(tf.TransformPoint(tuple(apply(W, p[None])[0])), p, atol=1e-6)
    # a later two-fragment plan in the same folder leaves no wedge files behind
    from dataclasses import replace

    two = replace(reduction, wedge=None, wedge_robot=None, wedge_robot_frame=None)
    monkeypatch.setattr(reduction_module, "reduce_fracture", lambda *a, **k: two)
    (out / "notes.txt").write_text("mine")
    main(["ct", "reduce", str(tmp_path / "ct.nii.gz"), "--out", str(out)])
    assert not any((out / n).exists() for n in ("wedge_reduction.tfm", "wedge_scanned.stl",
                                                  "wedge_reduced.stl"))
    assert (out / "notes.txt").exists() and (out / "reduction.tfm").exists()


def test_fracture_surface_axis_override():
    from kneenav.fracture.fracture_fit import fracture_surface

    box = trimesh.creation.box([40.0, 10.0, 10.0]).subdivide().subdivide()
    f = fracture_surface(box, [100.0, 0, 0], axis=[1.0, 0, 0], depth_mm=5.0)
    assert isinstance(f, FractureSurface) and np.allclose(f.points[:, 0], 20.0)


def test_assembled_candidates_are_scored_against_one_target(reduction):
    """After the joint refinement every distal candidate, rivals included, is scored against
    the same (post-joint) target, so the ambiguity check compares like with like."""
    from kneenav.fracture.assembly import assemble, main_faces, merge_faces
    from kneenav.fracture.fracture_fit import pose_score, rivals_of

    r = reduction
    prox, dist = main_faces(r.meshes[r.proximal], r.meshes[r.distal])
    wedge, fit = assemble(r.meshes[r.wedge.label], r.wedge.label, dist, prox, coarse=False)
    target = merge_faces(prox, wedge.to_distal, wedge.transform)
    assert len(fit.candidates) > 1
    for c in fit.candidates:
        assert c.score == pytest.approx(pose_score(c.transform, dist, target), abs=1e-12)
    assert fit.best in fit.candidates
    assert fit.rivals == rivals_of(fit.best, fit.candidates, dist.points)


def test_an_unplaceable_wedge_says_what_a_cli_user_can_do():
    from kneenav.fracture.assembly import wedge_faces

    with pytest.raises(KneenavError, match="limit of the planner, not a mistake") as e:
        wedge_faces(trimesh.creation.box([5.0, 5.0, 5.0]), [0, 0, 1.0])
    assert "--threshold" in str(e.value) and "pass fragments=" not in str(e.value)
