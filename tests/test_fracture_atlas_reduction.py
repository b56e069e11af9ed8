"""Reduction to an atlas (``kneenav ct reduce --to-atlas``): the oracle (the patient's own
femur as the atlas) recovers the simulator's reduction, and the CLI's user mistakes."""

import numpy as np
import pytest
from conftest import femur_path

from kneenav import Surface
from kneenav.anatomy.detection import detect_landmarks
from kneenav.atlas import Atlas
from kneenav.cli import main
from kneenav.ct.fragments import Fragments
from kneenav.fracture.atlas_reduction import reduce_to_atlas
from kneenav.fracture.labels import voxelize
from kneenav.fracture.reduction import reduction_errors
from kneenav.fracture.robot import patient_frame
from kneenav.fracture.simulate import simulate_fracture


def test_oracle_reduction_to_the_own_femur():
    s = Surface.load(femur_path("MC22_femur_r.ply"))
    lm = detect_landmarks(s)
    case = simulate_fracture(s, lm, np.random.default_rng(5), gap_mm=25.0, oblique_deg=10.0,
                             comminution_pieces=1, fov_mm=305.0)
    vol = voxelize([case.proximal, case.distal, *case.comminution], [1, 2, 3], 1.0)
    vols = tuple(float(np.count_nonzero(vol.array == k)) for k in (1, 2, 3))
    fr = Fragments(vol, vols, (False, False, False), "simulated")
    red = reduce_to_atlas(vol, "right", Atlas(s, lm, "own"), fragments=fr)
    assert (red.proximal, red.distal, red.comminution) == (1, 2, (3,))
    # the simulator moved the distal fragment by distal_displacement_mesh: undo it
    truth = np.linalg.inv(np.asarray(case.truth["distal_displacement_mesh"]))
    e_mm, e_deg = reduction_errors(red.transform, truth, red.distal_points())
    assert e_mm < 1.0 and e_deg < 0.5, (e_mm, e_deg)
    assert red.accepted, red.verdict.reasons
    d = red.to_dict()
    assert d["method"] == "atlas" and np.allclose(d["transform"], red.transform)
    # the robot parameters rebuild the transform about their pivot
    back = red.robot.transform(patient_frame(np.asarray(d["robot"]["pivot"])))
    np.testing.assert_allclose(back, red.transform, atol=1e-6)


@pytest.mark.parametrize("argv, message", [
    (["--to-atlas"], "--side"),
    (["--to-atlas", "--side", "left", "--no-ndt"], "--no-ndt"),
    (["--to-atlas", "--side", "left", "--max-rms", "1"], "--max-rms"),
    (["--side", "left"], "only with --to-atlas"),
    (["--atlas", "a.ply"], "only with --to-atlas"),
])
def test_to_atlas_user_errors(tmp_path, capsys, argv, message):
    assert main(["ct", "reduce", str(tmp_path / "ct.nii.gz"), *argv, "--out",
                 str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and message in err


def _measured(reasons=(), ambiguous=False, converged=True, rotation_deg=2.0, head=True,
              proximal_rms_mm=0.5):
    from types import SimpleNamespace

    r = SimpleNamespace(reasons=tuple(reasons), rotation_ambiguous=ambiguous,
                        fits_converged=converged, proximal_rms_mm=proximal_rms_mm,
                        distal_rms_mm=0.5, femoral_head_in_view=head,
                        scales=(1.0, 1.0, 1.0), timings={}, side_check=None,
                        malalignment=SimpleNamespace(rotation_deg=rotation_deg))
    return SimpleNamespace(result=r)


def test_without_comminution_the_plan_judges_its_own_pose_not_the_leg_length_one():
    # regression (ct simulate LHDL oblique small seed 0, own atlas, 2026-12-23): the plan
    # was 0.62 mm / 0.02 deg from the truth and its fragments 0.14 mm deep, yet rejected for
    # the measurement's "interpenetrate by 6.2 mm", a pose along the shaft the plan does not
    # use without comminution
    from kneenav.fracture.atlas_reduction import _verdict
    from kneenav.fracture.collision import Contact

    leg_pose = ("the reduced fragments interpenetrate by 6.2 mm: the two fits disagree",)
    touching = Contact(True, 0.14, 0.0)
    assert _verdict(_measured(leg_pose), touching, comminuted=False).accepted
    # with comminution the plan is the measurement's pose: its verdict stands
    assert not _verdict(_measured(leg_pose), touching, comminuted=True).accepted
    # the planned pose's own contact, and every other signal, still reject
    v = _verdict(_measured(), Contact(True, 0.9, 0.0), comminuted=False)
    assert not v.accepted and "0.90 mm > 0.5 mm" in v.reasons[-1]
    v = _verdict(_measured(ambiguous=True, converged=False, rotation_deg=150.0), touching,
                 comminuted=False)
    assert len(v.reasons) == 3 and not v.accepted
    assert "150 deg is implausible" in v.reasons[0]
    # a proximal piece of shaft loosely fitted has no periaxial angle here either
    assert _verdict(_measured(head=False), touching, comminuted=False).accepted
    v = _verdict(_measured(head=False, proximal_rms_mm=1.2), touching, comminuted=False)
    assert not v.accepted and "piece of shaft" in v.reasons[0]
