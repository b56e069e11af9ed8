"""``kneenav ct mesh|simulate|reduce``: files written, conventions, error lines and exit 2."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import femur_path

from kneenav.cli import main


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    rc = main(["ct", "simulate", str(femur_path("LHDL_CT_femur_r.ply")), "--fracture",
               "transverse", "--displacement", "small", "--seed", "4", "--crop", "40",
               "--out", str(out)])
    assert rc == 0
    return out


def test_simulate_writes_ct_labels_truth(simulated):
    from kneenav.volume import read_volume

    ct, labels = read_volume(simulated / "ct.nii.gz"), read_volume(simulated / "labels.nii.gz")
    assert ct.array.shape == labels.array.shape
    np.testing.assert_allclose(ct.ijk_to_lps, labels.ijk_to_lps)
    truth = json.loads((simulated / "truth.json").read_text())
    assert np.asarray(truth["transform"]).shape == (4, 4) and truth["seed"] == 4


def test_reduce_writes_the_plan(simulated, tmp_path, capsys):
    import SimpleITK as sitk

    rc = main(["ct", "reduce", str(simulated / "ct.nii.gz"), "--truth",
               str(simulated / "truth.json"), "--frame", "anatomical", "--out", str(tmp_path)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "error vs truth" in out and "robot parameters (anatomical frame" in out
    assert "verdict: ACCEPT" in out

    def strict(name):
        raise ValueError(f"{name} in reduction.json is not valid JSON")

    d = json.loads((tmp_path / "reduction.json").read_text(), parse_constant=strict)
    assert d["verdict"]["status"] == "accepted"
    T = np.asarray(d["transform"])
    tj = json.loads((simulated / "truth.json").read_text())
    truth, c = np.asarray(tj["transform"]), np.asarray(tj["fracture_center"])
    # same convention as truth.json: both carry the fracture centre to the same place
    assert np.linalg.norm((T[:3, :3] @ c + T[:3, 3]) - (truth[:3, :3] @ c + truth[:3, 3])) < 1
    assert {"alpha", "beta", "gamma", "tx", "ty", "tz"} <= set(d["robot"])
    np.testing.assert_allclose(_rebuild(d["robot"]), T, atol=1e-6)  # from reduction.json alone
    # the anatomical z: the proximal cortex's shaft axis (its principal axis was ~15 deg off)
    z, shaft = np.asarray(d["robot"]["axes"][2]), np.asarray(tj["shaft_axis"])
    assert np.degrees(np.arccos(z @ shaft / np.linalg.norm(shaft))) < 8
    for name in ("reduction.tfm", "proximal.stl", "distal_scanned.stl", "distal_reduced.stl",
                 "before_after.png"):
        assert (tmp_path / name).stat().st_size > 0
    # the ITK file holds the resampling (inverse) direction, as 3D Slicer expects
    tf = sitk.ReadTransform(str(tmp_path / "reduction.tfm"))
    p = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(tf.TransformPoint(tuple(T[:3, :3] @ p + T[:3, 3])), p, atol=1e-6)


def _rebuild(r: dict) -> np.ndarray:
    """The 4 x 4 a robot executes from reduction.json's parameters, pivot and axes."""
    from scipy.spatial.transform import Rotation

    F = np.eye(4)
    F[:3, :3], F[:3, 3] = np.asarray(r["axes"]).T, r["pivot"]
    local = np.eye(4)
    local[:3, :3] = Rotation.from_euler("xyz", [r["alpha"], r["beta"], r["gamma"]],
                                        degrees=True).as_matrix()
    local[:3, 3] = [r["tx"], r["ty"], r["tz"]]
    return F @ local @ np.linalg.inv(F)


def test_a_rejected_plan_exits_1_and_says_why(simulated, tmp_path, capsys):
    # a stricter policy than the CT's noise allows: the plan is made, written and rejected
    # (at a non-default iso-level: recorded, and warned about)
    rc = main(["ct", "reduce", str(simulated / "ct.nii.gz"), "--max-rms", "0.05",
               "--threshold", "650", "--out", str(tmp_path)])
    assert rc == 1
    out = capsys.readouterr().out
    assert "verdict: REJECT" in out and "> 0.05 mm" in out
    assert "measured accuracy at 700 HU only" in out
    d = json.loads((tmp_path / "reduction.json").read_text())
    assert d["verdict"]["status"] == "rejected" and d["policy"]["max_rms_mm"] == 0.05
    assert d["threshold_hu"] == 650
    assert any("700 HU only" in w for w in d["verdict"]["warnings"])


def test_mesh(simulated, tmp_path, capsys):
    assert main(["ct", "mesh", str(simulated / "ct.nii.gz"), "--threshold", "700", "300",
                 "--format", "ply", "--out", str(tmp_path)]) == 0
    assert "piece 1" in capsys.readouterr().out
    assert (tmp_path / "bone.ply").stat().st_size > 0


@pytest.mark.parametrize("argv, match", [
    (["ct", "mesh", "/nonexistent/ct.nii.gz", "--out", "{tmp}"], "CT not found"),
    (["ct", "reduce", "/nonexistent/ct.nii.gz", "--out", "{tmp}"], "CT not found"),
    (["ct", "mesh", "{file}", "--out", "{file}"], "is a file"),
    (["ct", "reduce", "{ct}", "--truth", "{file}", "--out", "{tmp}"], "not valid JSON"),
    (["ct", "reduce", "{ct}", "--max-rms", "-1", "--out", "{tmp}"], "--max-rms"),
    (["ct", "reduce", "{ct}", "--min-overlap", "2", "--out", "{tmp}"], "--min-overlap"),
    (["ct", "reduce", "{ct}", "--threshold", "nan", "--out", "{tmp}"], "--threshold nan"),
    (["ct", "reduce", "{ct}", "--threshold", "-5000", "--out", "{tmp}"], "--threshold -5000"),
])
def test_errors(simulated, tmp_path, capsys, argv, match):
    f = tmp_path / "x.txt"
    f.write_text("not json")
    argv = [a.format(tmp=tmp_path / "o", file=f, ct=simulated / "ct.nii.gz") for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and match in err


@pytest.mark.parametrize("opt, value", [("--crop", "-5"), ("--noise", "nan"), ("--voxel", "0")])
def test_simulate_option_errors_name_the_option(tmp_path, capsys, opt, value):
    rc = main(["ct", "simulate", str(femur_path("LHDL_CT_femur_r.ply")), opt, value,
               "--out", str(tmp_path)])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and f"{opt} {float(value)}" in err


def test_simulate_crop_0_is_the_whole_femur(tmp_path, monkeypatch):
    import kneenav.ct.simulate as sim
    from kneenav import KneenavError

    seen = {}

    def fake(surface, *a, **kw):
        seen.update(kw)
        raise KneenavError("stop here")

    monkeypatch.setattr(sim, "simulate_fracture", fake)
    assert main(["ct", "simulate", str(femur_path("LHDL_CT_femur_r.ply")), "--crop", "0",
                 "--out", str(tmp_path)]) == 2
    assert seen["crop_mm"] is None  # as studies/ct_reduction.py's --crop 0
