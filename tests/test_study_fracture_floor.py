"""The fracture study's floor carried through each displacement: a measurement that is
exactly the floor run's fit moved by the true motion leaves no residual (also through a
mirrored frame); one moved otherwise does."""


import numpy as np
from conftest import study_module
from scipy.spatial.transform import Rotation

from kneenav.fracture.decompose import decompose


def _study():
    return study_module("fracture_malalignment.py", "fracture_malalignment_floor")


def _rigid(rng, deg, mm):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * np.radians(deg) / 1.7).as_matrix()
    T[:3, 3] = rng.normal(scale=mm, size=3)
    return T


def _pair(rng, pid, mirrored, shift_x=0.0):
    F = _rigid(rng, 40, 80)  # scan -> case frame, the same in both runs
    if mirrored:
        F = F @ np.diag([-1.0, 1.0, 1.0, 1.0])
    E = _rigid(rng, 5, 3)  # the floor: the atlas's shape against the patient's
    motion = _rigid(rng, 30, 30)  # the distal piece's true motion, scan coordinates
    leg = 30.0
    floor_est = decompose(E, "right").as_dict() | {"leg_length_mm": leg}
    est = decompose(F @ motion @ np.linalg.inv(F) @ E, "right").as_dict()
    est = est | {"leg_length_mm": leg, "x_mm": est["x_mm"] + shift_x}
    truth = {k: 0.0 for k in est}
    common = {"arm": "contralateral", "patient": pid, "config": 0, "ok": True,
              "atlas_side": "right", "input_to_frame": F.tolist(), "accepted": True}
    return [common | {"rep": 0, "estimate": est, "truth": truth,
                      "displacement": (F @ motion @ np.linalg.inv(F) @ E).tolist(),
                      "true_motion": motion.tolist()},
            common | {"rep": 3, "estimate": floor_est, "truth": truth,
                      "displacement": E.tolist(), "true_motion": np.eye(4).tolist()}]


def test_an_error_made_by_the_floor_alone_leaves_no_residual():
    study = _study()
    rng = np.random.default_rng(5)
    records = _pair(rng, "A", False) + _pair(rng, "B", True)
    f = study.propagated_floor(records)["contralateral"]
    assert f["n"] == 2 and f["within"] == 2 and f["same_frame"] == 2
    assert max(f["residual_max"].values()) < 1e-9
    # the floor's error itself is not zero: it is carried, not removed
    assert max(f["predicted_error_mean"].values()) > 0.5


def test_an_error_the_displacement_added_is_the_residual():
    study = _study()
    rng = np.random.default_rng(6)
    f = study.propagated_floor(_pair(rng, "A", False, shift_x=2.0))["contralateral"]
    assert f["within"] == 0
    assert abs(f["residual_max"]["x_mm"] - 2.0) < 1e-9
    assert max(v for k, v in f["residual_max"].items() if k != "x_mm") < 1e-9


def test_the_floor_is_carried_in_the_simulators_own_convention():
    # independent of propagated_floor's formula: with the patient's own frame as the case
    # frame and no floor (the oracle), the prediction must be the simulator's truth, for a
    # left femur too (the reversed composition is degrees off)
    from conftest import femur_path

    from kneenav import Surface
    from kneenav.anatomy.detection import detect_landmarks
    from kneenav.fracture.simulate import simulate_fracture

    study = _study()
    s = Surface.load(femur_path("MC22_femur_l.ply"))
    lm = detect_landmarks(s)
    case = simulate_fracture(s, lm, np.random.default_rng(4), gap_mm=30.0)
    t = case.truth
    F = np.linalg.inv(np.asarray(t["frame_to_mesh"]))
    truth = {k: t[k] for k in (*study.DOFS[:-1], "leg_length_mm")}
    common = {"arm": "own", "patient": "MC22_l", "config": 0, "ok": True, "accepted": True,
              "atlas_side": "left", "input_to_frame": F.tolist(), "truth": truth}
    records = [common | {"rep": 0, "estimate": truth, "displacement": np.eye(4).tolist(),
                         "true_motion": t["distal_displacement_mesh"]},
               common | {"rep": 3, "estimate": truth, "displacement": np.eye(4).tolist(),
                         "true_motion": np.eye(4).tolist()}]
    f = study.propagated_floor(records)["own"]
    assert f["within"] == 1 and max(f["residual_max"].values()) < 1e-6
    assert max(abs(v) for v in f["cases"][0]["predicted_error"].values()) < 1e-6


def test_a_case_without_its_floor_run_is_left_out():
    study = _study()
    records = _pair(np.random.default_rng(7), "A", False)
    assert study.propagated_floor(records[:1]) == {}
    failed = [records[0], records[1] | {"ok": False}]
    assert study.propagated_floor(failed) == {}
