"""The fracture study's rotation-lever analysis: an x/y error made only by the rotation
error turning the true shift is explained entirely; one made otherwise is not."""


import numpy as np
import pandas as pd
import pytest
from conftest import study_module


def _study():
    return study_module("fracture_malalignment.py", "fracture_malalignment_study")


def _rows(rng, n, lever: bool):
    rot = rng.uniform(-12, 12, n)
    tx, ty = rng.uniform(-60, 60, n), rng.uniform(-50, 50, n)
    th = -np.radians(rot)
    ex = (np.cos(th) - 1) * tx - np.sin(th) * ty
    ey = np.sin(th) * tx + (np.cos(th) - 1) * ty
    if not lever:
        ex, ey = rng.normal(scale=3, size=n), rng.normal(scale=3, size=n)
    return pd.DataFrame({"arm": "LHDL", "rep": 0, "accepted": True, "rotation_deg": rot,
                         "truth_x_mm": tx, "truth_y_mm": ty, "x_mm": ex, "y_mm": ey})


def test_a_pure_lever_error_is_explained_and_noise_is_not():
    study = _study()
    rng = np.random.default_rng(3)
    lever = study.rotation_lever(_rows(rng, 20, True))["LHDL"]
    assert lever["n"] == 20 and lever["x_mm"][0] > 1.0
    assert lever["x_mm"][1] < 1e-9 and lever["y_mm"][1] < 1e-9
    assert min(lever["corr"]) > 0.999
    noise = study.rotation_lever(_rows(rng, 20, False))["LHDL"]
    assert noise["x_mm"][1] > noise["x_mm"][0] and noise["y_mm"][1] > noise["y_mm"][0]
    own = _rows(rng, 5, True).assign(arm="own")  # the oracle arm is left out
    assert "own" not in study.rotation_lever(own)


def test_angle_differences_are_the_shortest_turn():
    study = _study()
    df = pd.DataFrame({"rotation_deg": [179.0, -170.0], "x_mm": [300.0, -300.0]})
    out = study._turn(df - pd.DataFrame({"rotation_deg": [-179.0, 175.0], "x_mm": [0.0, 0.0]}))
    np.testing.assert_allclose(out.rotation_deg, [-2.0, 15.0])
    np.testing.assert_allclose(out.x_mm, [300.0, -300.0])
    np.testing.assert_allclose(study._turn(pd.Series([350.0], name="rotation_deg")), [-10.0])


def test_version_lever_recovers_a_known_share_of_the_version_difference():
    study = _study()
    rng = np.random.default_rng(5)
    dv = rng.uniform(-20, 20, 30)
    head = np.arange(30) % 2 == 0
    rot = np.where(head, 0.4, 0.9) * dv + rng.normal(scale=0.01, size=30)
    df = pd.DataFrame({"arm": "LHDL", "rep": 0, "accepted": True, "head": head,
                       "version_diff_deg": dv, "rotation_deg": rot})
    df = pd.concat([df, df.assign(arm="own"), df.assign(accepted=False, rotation_deg=99.0)])
    out = study.version_lever(df)
    assert set(out) == {"LHDL, head in view", "LHDL, no head in view"}
    assert out["LHDL, head in view"]["slope"] == pytest.approx(0.4, abs=0.01)
    assert out["LHDL, no head in view"]["slope"] == pytest.approx(0.9, abs=0.01)
    assert out["LHDL, head in view"]["n"] == 15 and out["LHDL, head in view"]["r"] > 0.99


def test_version_figure_is_drawn_for_both_proximal_kinds(tmp_path):
    study = _study()
    rng = np.random.default_rng(2)
    dv = rng.uniform(-20, 20, 12)
    df = pd.DataFrame({"arm": ["LHDL", "MC22_r"] * 6, "rep": 0, "accepted": True,
                       "head": np.arange(12) < 6, "version_diff_deg": dv,
                       "rotation_deg": 0.4 * dv})
    study._version_figure(df, tmp_path / "v.png")
    assert (tmp_path / "v.png").stat().st_size > 20_000
