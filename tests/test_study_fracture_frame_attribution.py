"""The fracture study's frame attribution: a displacement measured exactly but expressed in
a frame tilted and turned from the patient's is exact in the patient's frame, and the
true-z frame removes exactly the tilt."""


import numpy as np
from conftest import study_module
from scipy.spatial.transform import Rotation

from kneenav.fracture.decompose import DOF, Malalignment, displacement
from kneenav.transforms import invert


def _module():
    return study_module("fracture_frame_attribution.py", "fracture_frame_attribution")


def _rigid(rotvec_deg, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    T[:3, 3] = t
    return T


TRUTH = {"x_mm": 40.0, "y_mm": -25.0, "z_mm": 6.0, "flexion_extension_deg": 8.0,
         "varus_valgus_deg": -4.0, "rotation_deg": 35.0}


def _record(E, side="right"):
    """The true motion measured exactly, in the true frame composed with ``E``."""
    f2m = _rigid([10.0, -20.0, 70.0], [100.0, -40.0, 300.0])  # true case frame -> scan
    D_true = displacement(Malalignment(**TRUTH), side)
    D_meas = invert(E) @ D_true @ E
    rec = {"input_to_frame": invert(f2m @ E).tolist(), "displacement": D_meas.tolist(),
           "side": side, "atlas_side": side, "truth": dict(TRUTH, leg_length_mm=20.0),
           "error": {"leg_length_mm": 0.3},
           "true_motion": (f2m @ D_true @ invert(f2m)).tolist()}
    return rec, f2m


def _mirrored_record(E, truth=TRUTH):
    """A left patient measured with a right atlas: the measured case frame is the true one
    reflected in x (lateral +, as the pipeline's mirrored frame), then turned by ``E``."""
    f2m = _rigid([-15.0, 30.0, -60.0], [-80.0, 20.0, 150.0])
    Mx = np.diag([-1.0, 1.0, 1.0, 1.0])
    F = invert(E) @ Mx @ invert(f2m)  # scan -> measured (mirrored) case frame
    D_scan = f2m @ displacement(Malalignment(**truth), "left") @ invert(f2m)
    rec = {"input_to_frame": F.tolist(), "displacement": (F @ D_scan @ invert(F)).tolist(),
           "side": "left", "atlas_side": "right", "truth": dict(truth, leg_length_mm=20.0),
           "error": {"leg_length_mm": 0.0}, "true_motion": D_scan.tolist()}
    return rec, f2m


def test_a_mirrored_measurement_keeps_its_clinical_signs_in_every_frame():
    mod = _module()
    rec, f2m = _mirrored_record(np.eye(4))  # exact
    a = mod.attribute(rec, f2m)
    for f in mod.FRAMES:
        assert max(abs(a[f][k]) for k in DOF) < 1e-9, f
    # the measured origin moved (3, -2) mm: the patient's z frame keeps it, the true one not
    rec, f2m = _mirrored_record(_rigid([0.0, 0.0, 0.0], [3.0, -2.0, 0.0]))
    a = mod.attribute(rec, f2m)
    assert max(abs(a["true_frame"][k]) for k in DOF) < 1e-9
    assert max(abs(a["measured"][k]) for k in DOF) > 1.0
    assert all(abs(a["true_z"][k] - a["measured"][k]) < 1e-9 for k in DOF)
    # turned and tilted: exact in the true frame, a tilt alone removed by the true z
    rec, f2m = _mirrored_record(_rigid([4.0, 0.0, 7.0], [2.0, 1.0, 0.0]))
    a = mod.attribute(rec, f2m)
    assert max(abs(a["true_frame"][k]) for k in DOF) < 1e-9
    assert max(abs(a["atlas_frame"][k]) for k in DOF) < 1e-9
    assert abs(a["measured"]["x_mm"]) > 1.0


def test_an_angle_error_across_180_deg_is_the_short_turn():
    mod = _module()
    rec, f2m = _record(np.eye(4))
    rec["truth"]["rotation_deg"] = 175.0
    rec["displacement"] = displacement(Malalignment(**dict(TRUTH, rotation_deg=-175.0)),
                                       "right").tolist()  # measured -175: 10 deg further
    del rec["true_motion"]  # (no atlas-frame score without it)
    a = mod.attribute(rec, f2m)
    assert "atlas_frame" not in a
    for f in ("measured", "true_z", "true_frame"):
        assert abs(a[f]["rotation_deg"] - 10.0) < 1e-6, f


def test_an_exact_pose_in_a_tilted_turned_frame_is_exact_in_the_patients_frame():
    mod = _module()
    for side in ("right", "left"):
        rec, f2m = _record(_rigid([4.0, -3.0, 9.0], [0.0, 0.0, 0.0]), side)
        a = mod.attribute(rec, f2m)
        assert max(abs(a["true_frame"][k]) for k in DOF) < 1e-9
        assert max(abs(a["atlas_frame"][k]) for k in DOF) < 1e-9  # its own axes: exact
        assert abs(a["measured"]["x_mm"]) > 1.0  # the turned frame's lever on the shift
        assert a["true_frame"]["leg_length_mm"] == 0.3  # no frame's


def test_the_true_z_frame_removes_a_tilt_and_keeps_a_turn():
    mod = _module()
    rec, f2m = _record(_rigid([5.0, 0.0, 0.0], [0.0, 0.0, 0.0]))  # a tilt alone
    a = mod.attribute(rec, f2m)
    assert max(abs(a["true_z"][k]) for k in DOF) < 1e-9
    assert abs(a["measured"]["varus_valgus_deg"]) > 0.5
    # tilted about both axes, the measured x projected on the patient's transverse plane
    # turns by a second-order amount (here 0.06 deg)
    rec, f2m = _record(_rigid([5.0, 2.0, 0.0], [0.0, 0.0, 0.0]))
    a = mod.attribute(rec, f2m)
    assert max(abs(a["true_z"][k]) for k in DOF) < 0.1
    rec, f2m = _record(_rigid([0.0, 0.0, 8.0], [0.0, 0.0, 0.0]))  # a turn about z alone
    a = mod.attribute(rec, f2m)
    assert all(abs(a["true_z"][k] - a["measured"][k]) < 1e-9 for k in DOF)
    assert abs(a["measured"]["y_mm"]) > 1.0


def test_summary_counts_the_runs_outside_a_tolerance_per_frame():
    mod = _module()
    rec, f2m = _record(_rigid([0.0, 0.0, 25.0], [0.0, 0.0, 0.0]))
    s = mod.summarise([("LHDL", mod.attribute(rec, f2m))], {"x_mm": 10.0, "y_mm": 10.0})
    assert s["LHDL"]["n"] == 1
    assert s["LHDL"]["measured"]["outside"] == 1 and s["LHDL"]["true_frame"]["outside"] == 0


def test_main_reads_the_recorded_true_frame_and_writes_the_summary(tmp_path, capsys):
    """Records made since the study stores ``truth_frame_to_mesh`` need no re-simulation
    (so no shared femurs)."""
    import json

    mod = _module()
    rec, f2m = _record(_rigid([0.0, 0.0, 25.0], [0.0, 0.0, 0.0]))
    rec.update(key="P/c0/LHDL/r0", ok=True, accepted=True, rep=0, arm="LHDL", atlas="LHDL",
               patient="P",
               base="P", config=0, truth_frame_to_mesh=f2m.tolist())
    rec["error"].update({k: 0.0 for k in DOF})
    (tmp_path / "results.jsonl").write_text(json.dumps(rec) + "\n")
    assert mod.main([str(tmp_path), "--seed", "0"]) == 0
    s = json.loads((tmp_path / "frame_attribution.json").read_text())
    assert s["LHDL"]["n"] == 1 and s["LHDL"]["true_frame"]["outside"] == 0
    assert s["LHDL"]["measured"]["outside"] == 1  # a 25 deg turn levers the 47 mm shift
    assert s["LHDL (independent)"]["n"] == 1  # P is not derived from LHDL's bone
    assert "LHDL" in capsys.readouterr().out


def test_a_wrong_pose_is_wrong_in_the_atlas_frame_too():
    """The atlas frame scores the pose, not the axes: a distal fragment measured 6 deg
    off in flexion is 6 deg off there, in a frame turned or not."""
    mod = _module()
    for E in (np.eye(4), _rigid([0.0, 0.0, 12.0], [0.0, 0.0, 0.0])):
        rec, f2m = _record(E)
        wrong = displacement(Malalignment(**dict(TRUTH, flexion_extension_deg=14.0)), "right")
        rec["displacement"] = (invert(E) @ wrong @ E).tolist()
        a = mod.attribute(rec, f2m)
        assert abs(a["true_frame"]["flexion_extension_deg"] - 6.0) < 1e-6
        assert abs(abs(a["atlas_frame"]["flexion_extension_deg"]) - 6.0) < 0.5
