"""The intact femurs' asymmetry (issue #10's contralateral target): zero against the
patient's own femur, a known twist of the atlas's distal part recovered as that rotation,
and a displaced case's error predicted from it."""

from dataclasses import replace

import numpy as np
import pytest
from conftest import femur_path, study_module
from scipy.spatial.transform import Rotation

from kneenav import Surface
from kneenav.anatomy.detection import detect_landmarks
from kneenav.atlas import Atlas
from kneenav.fracture.decompose import DOF, Malalignment
from kneenav.fracture.simulate import simulate_fracture


def _module():
    return study_module("fracture_contralateral_asymmetry.py", "fracture_contralateral_asymmetry")


@pytest.fixture(scope="module")
def femur():
    s = Surface.load(femur_path("MC22_femur_r.ply"))
    return s, detect_landmarks(s)


def _case(femur, m):
    s, lm = femur
    return simulate_fracture(s, lm, np.random.default_rng(3), gap_mm=40.0, oblique_deg=0.0,
                             malalignment=m)


def _turned_below(femur, case, theta_deg, tilt_deg=0.0, shift_mm=0.0):
    """The femur with everything below the middle of the gap turned by theta about the case
    frame's z (through the case origin), optionally also tilted about its x and moved along
    z: an atlas whose distal part is twisted (tilted, lower)."""
    s, lm = femur
    F = np.asarray(case.truth["frame_to_mesh"])
    R = np.eye(4)
    R[:3, :3] = (Rotation.from_rotvec([np.radians(tilt_deg), 0, 0])
                 * Rotation.from_rotvec([0, 0, np.radians(theta_deg)])).as_matrix()
    R[2, 3] = shift_mm
    T = F @ R @ np.linalg.inv(F)
    zc = -case.truth["gap_mm"] / 2  # frame z of the gap's middle

    def turn(P):
        P = np.atleast_2d(P)
        below = (np.c_[P, np.ones(len(P))] @ np.linalg.inv(F).T)[:, 2] < zc
        out = P.copy()
        out[below] = (np.c_[P[below], np.ones(below.sum())] @ T.T)[:, :3]
        return out

    m = s.mesh.copy()
    m.vertices = turn(m.vertices)
    pts = {k: turn(getattr(lm, k))[0] for k in (
        "knee_center", "medial_epicondyle", "lateral_epicondyle", "medial_posterior_condyle",
        "lateral_posterior_condyle", "trochlear_groove", "intercondylar_notch")}
    return Atlas(Surface.from_mesh(m), replace(lm, **pts), "turned")


def _off_landmarks(lm):
    """The same femur's landmarks moved 3 mm and turned 2 deg: the fits start off."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians([1.0, -1.0, 1.5])).as_matrix()
    T[:3, 3] = [2.0, -1.5, 1.5]
    c = lm.knee_center
    C = np.eye(4)
    C[:3, 3] = c
    return lm.transformed(C @ T @ np.linalg.inv(C))


NO_MOTION = Malalignment(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def test_the_patients_own_femur_has_no_asymmetry(femur):
    mod = _module()
    case = _case(femur, NO_MOTION)
    a = mod.intact_asymmetry(case, *femur, Atlas(*femur, "own"), head=True, turns=[0],
                             shifts=[0])
    for k in DOF:
        assert abs(a["estimate"][k]) < 0.02, k
    assert a["converged"] and a["proximal_rms_mm"] < 0.01


def test_the_patients_own_femur_mirrored_has_no_asymmetry(femur):
    """A right patient against a left atlas (its own femur mirrored): the pieces are
    mirrored onto the atlas's side, as the pipeline does."""
    from kneenav.anatomy.mirror import mirror

    mod = _module()
    case = _case(femur, NO_MOTION)
    sm, lmm, _ = mirror(*femur)
    a = mod.intact_asymmetry(case, *femur, Atlas(sm, lmm, "own, mirrored"), head=True,
                             turns=[0], shifts=[0])
    assert a["atlas_side"] == "left"
    for k in DOF:
        assert abs(a["estimate"][k]) < 0.02, k


@pytest.mark.parametrize("head", [True, False])
def test_no_asymmetry_is_found_from_an_offset_start(femur, head):
    """The patient's own femur with its landmarks 3 mm / 2 deg off: the fits must move back
    to the identity (no motion reads the same in any frame), with the femoral head in view
    (three scales) or a proximal piece of shaft (one scale; cropped by a 30.5 cm scan)."""
    mod = _module()
    s, lm = femur
    case = simulate_fracture(s, lm, np.random.default_rng(3), gap_mm=30.0, oblique_deg=0.0,
                             malalignment=NO_MOTION, fov_mm=None if head else 305.0)
    a = mod.intact_asymmetry(case, s, lm, Atlas(s, _off_landmarks(lm), "own, off"), head=head,
                             turns=[-10, 0], shifts=[0, 5])
    assert a["converged"]
    for k in DOF:
        assert abs(a["estimate"][k]) < 0.05, (k, a["estimate"])


@pytest.mark.parametrize("theta", [-8.0, 6.0])
def test_a_twisted_distal_part_is_that_rotation(femur, theta):
    """The patient's distal part sits turned by -theta against the atlas's: on a right
    femur, turned right-hand about +z (proximal) is internal, so rotation = +theta."""
    mod = _module()
    case = _case(femur, NO_MOTION)
    a = mod.intact_asymmetry(case, *femur, _turned_below(femur, case, theta), head=True,
                             turns=[-10, 0, 10], shifts=[0])
    e = a["estimate"]
    assert e["rotation_deg"] == pytest.approx(theta, abs=0.05)
    for k in ("x_mm", "y_mm", "flexion_extension_deg", "varus_valgus_deg"):
        assert abs(e[k]) < 0.05, k


def test_the_pipelines_error_is_the_asymmetry_carried_through_the_displacement(femur):
    """The pipeline on a displaced case with an atlas whose part below the gap is twisted
    7 deg, tilted 4 deg and 6 mm lower (so the run's axial position, from the comminution,
    is not the registration's): its error is that asymmetry carried through the displacement
    (within 0.1 mm / 0.1 deg), which is not the asymmetry's own numbers once the fragment is
    turned 30 deg about the shaft."""
    from kneenav.fracture.malalignment import malalignment, score

    mod = _module()
    m = Malalignment(12.0, -20.0, 4.0, 8.0, -5.0, 30.0)
    case = _case(femur, m)
    atlas = _turned_below(femur, case, 7.0, tilt_deg=4.0, shift_mm=-6.0)
    r = malalignment(case.proximal, case.distal, list(case.comminution), "right", atlas)
    d = r.as_dict()
    truth = {**{k: getattr(m, k) for k in DOF}, "leg_length_mm": case.truth["gap_mm"]}
    r0 = {"ok": True, "arm": "x", "patient": "p", "config": 0, "rep": 0, "accepted": r.accepted,
          "input_to_frame": d["input_to_frame"], "displacement": d["displacement"],
          "true_motion": case.truth["distal_displacement_mesh"], "atlas_side": "right",
          "estimate": {k: d[k] for k in truth}, "truth": truth,
          "axial_correction_mm": r.axial_correction_mm}
    a = mod.intact_asymmetry(case, *femur, atlas, head=r.femoral_head_in_view,
                             turns=[-10, 0, 10], shifts=[-5, 0, 5])
    res = mod.study.propagated_floor([r0, mod.as_floor(a, r0)])["x"]["cases"][0]["residual"]
    for k in mod.DOF5:
        assert abs(res[k]) < 0.1, (k, res)
    assert abs(r.axial_correction_mm) > 3.0  # the axial correction matters here
    err = score(d, truth)["error"]
    # turned 30 deg about the shaft, the twist is no longer the asymmetry's x/y
    assert max(abs(err[k] - a["estimate"][k]) for k in ("x_mm", "y_mm")) > 1.0


def _record(error, residual, accepted=True, **extra):
    keys = (*DOF, "leg_length_mm")
    return {"patient": "p", "config": 0, "accepted": accepted, "asymmetry_converged": True,
            "error": {k: error.get(k, 0.0) for k in keys},
            "residual": {k: residual.get(k, 0.0) for k in (*DOF, "leg_length_mm")}, **extra}


def test_the_ceiling_counts_the_cases_whose_floor_alone_is_outside_a_tolerance():
    """The floor is the error minus the residual: a run 12 mm off in x whose residual is
    4 mm has a floor of 8 mm (within), one 6 deg off in varus/valgus with no residual a
    floor outside (5 deg); a varus/valgus floor of 179 minus -179 deg wraps to -2; failed and
    unconverged cases are not counted."""
    mod = _module()
    cases = [
        _record({"x_mm": 12.0}, {"x_mm": 4.0}),                                  # floor in, run out
        _record({"varus_valgus_deg": 6.0}, {}),                                  # floor out
        _record({"varus_valgus_deg": 179.0}, {"varus_valgus_deg": -179.0}, accepted=False),
        _record({"leg_length_mm": 11.0}, {"leg_length_mm": 11.0}),  # floor in, run out (leg)
        _record({"x_mm": 3.0}, {}),                                             # both in
        {"patient": "q", "config": 1, "failed": "no fit"},
        {**_record({"x_mm": 50.0}, {}), "asymmetry_converged": False},
    ]
    c = mod.ceiling(cases)
    assert (c["n"], c["floor_within"], c["run_within"], c["both"]) == (5, 4, 1, 1)
    assert (c["accepted"], c["accepted_floor_within"]) == (4, 3)
    assert c["outside"] == [("p", 0, ["varus_valgus_deg"])]
    # at the tolerance itself the floor is within
    assert mod.ceiling([_record({"y_mm": 10.0}, {})])["floor_within"] == 1


def test_a_saved_report_is_printed_and_a_wrong_file_is_one_error(tmp_path, capsys):
    mod = _module()
    saved = {"arm": "LHDL", "seed": 0, "people": {},
             "cases": [{**_record({"x_mm": 3.0}, {}), "head": True, "asymmetry": {
                 k: 0.0 for k in mod.DOF5}, "floor_minus_asymmetry": None,
                 "scales_asymmetry_minus_run": 0.01, "within": True}]}
    f = tmp_path / "asym.json"
    f.write_text(__import__("json").dumps(saved))
    assert mod.main(["--report", str(f)]) == 0
    out = capsys.readouterr().out
    assert "within the clinical tolerances in x, y, FE, VV: 1 of 1" in out
    bad = tmp_path / "bad.json"
    for text in ("[1, 2]", '{"people": {}, "cases": [{"patient": "p"}]}', "not json"):
        bad.write_text(text)
        assert mod.main(["--report", str(bad)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error:") and err.count("\n") == 1 and "--json" in err
    assert mod.main(["--report", str(tmp_path / "missing.json")]) == 2


def test_a_degenerate_three_scale_fit_falls_back_to_one_scale(femur, monkeypatch):
    """Regression (seed 3's S06 c0 with LHDL: the 3-scale intact fit degenerated and the
    whole case failed): a start whose 3-scale fit raises is fitted with one scale."""
    import kneenav.registration as reg

    mod = _module()
    case = _case(femur, NO_MOTION)
    real = reg.icp

    def icp(*args, model=None, **kw):
        if getattr(model, "free_axes", None) == (True, True, True):
            raise mod.KneenavError("scaled-rigid ICP degenerated")
        return real(*args, model=model, **kw)

    monkeypatch.setattr(reg, "icp", icp)
    a = mod.intact_asymmetry(case, *femur, Atlas(*femur, "own"), head=True, turns=[0],
                             shifts=[0])
    assert a["converged"] and a["proximal_rms_mm"] < 0.01
    assert a["scales"][0] == pytest.approx(a["scales"][2], abs=1e-9)  # one scale


def test_an_atlas_no_start_can_scale_to_is_one_error(femur):
    """An atlas 0.72 x the patient's size (it would need 1.39, over 1.25): every start's fit
    leaves the plausible scales or degenerates, and the error says so, naming the last."""
    s, lm = femur
    mod = _module()
    case = _case(femur, NO_MOTION)
    S = np.diag([0.72, 0.72, 0.72, 1.0])  # the patient needs 1.39 (> 1.25)
    tiny = Atlas(s.transformed(S), lm.transformed(S), "tiny")
    with pytest.raises(mod.KneenavError,
                       match=r"could not be fitted within the atlas's scale range from any"):
        mod.intact_asymmetry(case, s, lm, tiny, head=True, turns=[0], shifts=[0])


def test_a_piece_of_shaft_refit_is_not_trapped_along_the_shaft(femur):
    """Regression (issue #10's contralateral target, seed 0's MC22 right c1 against the
    mirrored MC22 left): the proximal piece of shaft's refit settled 1.0 deg about the shaft
    from the intact femurs' own fit (0.009 mm RMS above it), so the error missed the
    person's asymmetry carried through the displacement by 1.0 deg; restarted along the
    shaft it is within 0.1 mm / 0.3 deg of it."""
    from kneenav.atlas import load_atlas
    from kneenav.fracture.malalignment import malalignment

    mod = _module()
    s, lm = femur
    pid = "MC22_femur_r"
    case = mod.study.simulate_configuration(s, lm, 1, mod.study.case_rng(0, 1, pid))
    atlas = load_atlas(femur_path("MC22_femur_l.ply"), side="left")
    r = malalignment(case.proximal, case.distal, list(case.comminution), "right", atlas)
    assert not r.femoral_head_in_view
    d = r.as_dict()
    truth = {k: case.truth[k] for k in (*DOF, "leg_length_mm")}
    r0 = {"ok": True, "arm": "x", "patient": pid, "config": 1, "rep": 0,
          "accepted": r.accepted, "input_to_frame": d["input_to_frame"],
          "displacement": d["displacement"],
          "true_motion": case.truth["distal_displacement_mesh"], "atlas_side": "left",
          "estimate": {k: d[k] for k in truth}, "truth": truth,
          "axial_correction_mm": r.axial_correction_mm}
    a = mod.intact_asymmetry(case, s, lm, atlas, head=False, turns=[-10, 0, 10],
                             shifts=[-10, 0, 10])
    res = mod.study.propagated_floor([r0, mod.as_floor(a, r0)])["x"]["cases"][0]["residual"]
    assert abs(res["rotation_deg"]) < 0.3, res
    for k in ("x_mm", "y_mm"):
        assert abs(res[k]) < 0.1, res
    for k in ("flexion_extension_deg", "varus_valgus_deg"):
        assert abs(res[k]) < 0.1, res
