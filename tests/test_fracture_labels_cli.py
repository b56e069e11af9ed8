"""``kneenav fracture simulate --labels`` and ``malalignment --labels`` end to end (the
oracle: the patient's own femur as the atlas), and every user mistake of the label input."""

import json

import numpy as np
import pytest
from conftest import femur_path

from kneenav.cli import main
from kneenav.fracture.decompose import DOF
from kneenav.volume import Volume, write_volume


def test_simulate_labels_then_measure(tmp_path, capsys):
    femur = femur_path("MC22_femur_r.ply")
    case = tmp_path / "case"
    assert main(["fracture", "simulate", str(femur), "--gap", "30", "--oblique", "15",
                 "--seed", "1", "--pieces", "2", "--fov", "305", "--labels",
                 "--voxel-size", "1.0", "--out", str(case)]) == 0
    assert "labels.nii.gz: proximal 1, distal 2, comminution 3, 4" in capsys.readouterr().out
    out = tmp_path / "m"
    rc = main(["fracture", "malalignment", "--labels", str(case / "labels.nii.gz"),
               "--side", "right", "--atlas", str(femur), "--truth", str(case / "truth.json"),
               "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0 and "leg length from voxel counts" in text
    truth = json.loads((case / "truth.json").read_text())
    est = json.loads((out / "malalignment.json").read_text())
    assert est["input"] == "labels" and est["labels"]["comminution"] == [3, 4]
    for k in DOF:  # the oracle through 1 mm voxels
        assert abs(est[k] - truth[k]) <= 0.5, (k, est[k], truth[k])
    assert abs(est["leg_length_mm"] - truth["leg_length_mm"]) <= 0.5
    # the paper's two-section estimate from voxel counts: the taper between the two
    # sections, not the voxels, limits it (measured +0.7 mm on this kind of case)
    assert abs(est["leg_length_voxels_mm"] - truth["leg_length_mm"]) <= 1.5
    assert est["comminution_volume_voxels_mm3"] > 0
    assert (out / "malalignment.png").stat().st_size > 10_000


def test_labels_with_two_atlases_are_judged_against_each_other(tmp_path, capsys):
    femur = femur_path("MC22_femur_r.ply")
    case = tmp_path / "case"
    assert main(["fracture", "simulate", str(femur), "--gap", "30", "--seed", "1", "--labels",
                 "--voxel-size", "1.0", "--out", str(case)]) == 0
    out = tmp_path / "m"
    rc = main(["fracture", "malalignment", "--labels", str(case / "labels.nii.gz"),
               "--side", "right", "--atlas", str(femur), "--atlas", str(femur),
               "--out", str(out)])
    text = capsys.readouterr().out
    est = json.loads((out / "malalignment.json").read_text())
    # the same atlas twice: both accepted, no disagreement, the label result kept whole
    assert rc == 0 and [c["accepted"] for c in est["atlas_choice"]] == [True, True]
    assert est["input"] == "labels" and est["unreliable"] == [] and "disagree" not in text


@pytest.fixture()
def small_labels(tmp_path):
    a = np.zeros((30, 20, 20), np.uint8)
    a[2:12, 5:15, 5:15], a[18:28, 5:15, 5:15] = 1, 2
    p = tmp_path / "labels.nii.gz"
    write_volume(Volume(a, (1.0, 1.0, 1.0)), p)
    return p


def _error(capsys, *argv) -> str:
    assert main(["fracture", "malalignment", "--side", "right", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and err.count("\n") == 1, err
    return err


def test_label_user_errors(tmp_path, small_labels, capsys):
    import SimpleITK as sitk

    assert "not both" in _error(capsys, "--labels", str(small_labels), "--proximal", "p.ply")
    assert "not both" in _error(capsys, "--labels", str(small_labels), "--comminution")
    assert "--proximal and --distal" in _error(capsys, "--proximal", "p.ply")
    assert "distal label 5 has no voxel" in _error(capsys, "--labels", str(small_labels),
                                                     "--label-distal", "5")
    assert "comminution label 3" in _error(capsys, "--labels", str(small_labels),
                                           "--label-comminution", "3")
    empty = tmp_path / "empty.nrrd"
    write_volume(Volume(np.zeros((4, 4, 4), np.uint8), (1.0, 1.0, 1.0)), empty)
    assert "empty" in _error(capsys, "--labels", str(empty))
    flat = tmp_path / "flat.nii.gz"
    sitk.WriteImage(sitk.GetImageFromArray(np.ones((8, 8), np.uint8)), str(flat))
    assert "2-D" in _error(capsys, "--labels", str(flat))
    text = tmp_path / "notes.nii.gz"
    text.write_text("not an image")
    assert "could not read" in _error(capsys, "--labels", str(text))
    assert "not found" in _error(capsys, "--labels", str(tmp_path / "none.nii.gz"))
