"""Stylus pivot calibration: a known tip recovered from noisy poses (pivot and sphere fit),
clear errors for too little motion, the CLI and the server's stylus-pivot commands."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pyigtl
import pytest
from scipy.spatial.transform import Rotation

from kneenav.cli import main
from kneenav.errors import KneenavError
from kneenav.navigation import NavigationSession, calibrate_stylus
from kneenav.navigation import demo as sim
from kneenav.navigation.igtl import NavigationServer

TIP = np.array([1.5, -2.0, 155.0])  # tip in the stylus marker frame (mm)
PIVOT = np.array([30.0, -60.0, -1400.0])  # the divot in the tracker frame


def pivot_poses(n=300, cone_deg=30.0, noise_mm=0.25, seed=0, single_axis=False):
    """Stylus marker -> tracker poses with the tip held in the divot; every pose's
    position carries ``noise_mm`` Gaussian noise per axis."""
    rng = np.random.default_rng(seed)
    base = Rotation.random(random_state=rng)
    out = np.empty((n, 4, 4))
    for k in range(n):
        if single_axis:
            rv = np.radians(cone_deg) * np.sin(2 * np.pi * k / n) * np.array([1.0, 0, 0])
        else:
            phi, a = rng.uniform(0, 2 * np.pi), np.radians(cone_deg) * np.sqrt(rng.uniform())
            rv = a * np.array([np.cos(phi), np.sin(phi), 0.0])
        R = (Rotation.from_rotvec(rv) * base).as_matrix()
        out[k] = np.eye(4)
        out[k, :3, :3] = R
        out[k, :3, 3] = PIVOT - R @ TIP + rng.normal(0, noise_mm, 3)
    return out


@pytest.mark.parametrize("method", ["pivot", "sphere"])
def test_recovers_a_known_tip_within_half_a_millimetre(method):
    for seed in range(3):
        c = calibrate_stylus(pivot_poses(seed=seed), method)
        assert np.linalg.norm(c.tip_offset - TIP) < 0.5, (method, seed, c.summary())
        assert np.linalg.norm(c.pivot_point - PIVOT) < 0.5
        assert 0.3 < c.rms_mm < 0.6  # ~ sqrt(3) x 0.25 mm
        assert c.method == method and c.n_poses == 300
        P = pivot_poses(5, seed=seed + 10, noise_mm=0.0)
        assert np.allclose(c.tip(P), PIVOT, atol=0.5)  # tip = pose @ [offset, 1]
        assert c.tip(P[0]).shape == (3,)


def test_too_little_or_degenerate_motion_is_a_clear_error():
    with pytest.raises(KneenavError, match="turned only"):
        calibrate_stylus(pivot_poses(cone_deg=5.0))
    for method in ("pivot", "sphere"):
        with pytest.raises(KneenavError, match="single axis"):
            calibrate_stylus(pivot_poses(cone_deg=30.0, single_axis=True), method)
    with pytest.raises(KneenavError, match="at least 10 poses"):
        calibrate_stylus(pivot_poses(5))
    with pytest.raises(KneenavError, match="method"):
        calibrate_stylus(pivot_poses(), "circle")
    bad = pivot_poses(20)
    bad[3, :3, :3] *= 2.0
    with pytest.raises(KneenavError, match="not rigid"):
        calibrate_stylus(bad)


def test_cli_calibrate_stylus(tmp_path, capsys):
    P = pivot_poses(seed=4)
    f = tmp_path / "poses.txt"
    np.savetxt(f, P.reshape(len(P), 16), header="16 numbers per pose, row by row")
    out = tmp_path / "stylus.json"
    assert main(["calibrate", "stylus", str(f), "--method", "sphere", "--out", str(out)]) == 0
    assert "tip offset" in capsys.readouterr().out
    d = json.loads(out.read_text())
    assert np.linalg.norm(np.array(d["tip_offset"]) - TIP) < 0.5 and d["method"] == "sphere"
    j = tmp_path / "poses.json"
    j.write_text(json.dumps({"poses": P[:, :3].tolist()}))  # 3 x 4 poses are refused
    assert main(["calibrate", "stylus", str(j)]) == 2
    assert "shape" in capsys.readouterr().err
    j.write_text(json.dumps(pivot_poses(cone_deg=4.0).tolist()))
    assert main(["calibrate", "stylus", str(j)]) == 2
    assert capsys.readouterr().err.startswith("error: the stylus turned only")


def _tf(M, device):
    return SimpleNamespace(message_type="TRANSFORM", device_name=device, matrix=M)


def _cmd(text):
    return SimpleNamespace(message_type="STRING", device_name="Cmd", string=text)


def test_server_stylus_pivot_then_raw_marker_poses_give_tips():
    srv = NavigationServer(NavigationSession(sim.demo_atlas(), "right"))
    r = srv.handle(_cmd("collect anterior"))
    assert "ok collect" in r[-1].string
    r = srv.handle(_tf(pivot_poses(1)[0], "StylusToReference"))
    assert "not calibrated" in r[-1].string  # said once per collection, nothing collected
    assert srv.handle(_tf(pivot_poses(1)[0], "StylusToReference")) == []
    assert "anterior" not in srv.session.regions
    assert "recording" in srv.handle(_cmd("stylus-pivot start"))[-1].string
    for P in pivot_poses(200, seed=2):
        assert srv.handle(_tf(P, "StylusToReference")) == []
    r = srv.handle(_cmd("stylus-pivot stop"))
    assert r[-1].string.startswith("ok stylus-pivot: tip offset"), r[-1].string
    assert np.linalg.norm(srv.stylus.tip_offset - TIP) < 0.5
    # calibrated: a marker pose is a stylus tip, collected and kept for landmark/verify
    srv.handle(_cmd("collect medial"))
    for P in pivot_poses(3, seed=3, noise_mm=0.0):
        srv.handle(_tf(P, "StylusToReference"))
    assert np.allclose(srv.session.regions["medial"], PIVOT, atol=0.5)
    assert np.allclose(srv.tip, PIVOT, atol=0.5)
    scaled = pivot_poses(1, seed=3)[0]
    scaled[:3, :3] *= 1.1
    assert "not a rigid pose" in srv.handle(_tf(scaled, "StylusToReference"))[-1].string
    assert len(srv.session.regions["medial"]) == 3
    r = srv.handle(_cmd("stylus-pivot stop"))
    assert "without stylus-pivot start" in r[-1].string
    srv.handle(_cmd("stylus-pivot start"))
    assert "at least 10 poses" in srv.handle(_cmd("stylus-pivot stop"))[-1].string
    assert srv.stylus is not None  # a failed calibration keeps the previous one
    assert "usage" in srv.handle(_cmd("stylus-pivot sideways"))[-1].string
    assert "ok reset" in srv.handle(_cmd("reset"))[-1].string
    assert srv.stylus is not None  # reset clears the patient, not the instrument


def test_stylus_pivot_over_the_wire(tmp_path):
    srv = NavigationServer(NavigationSession(sim.demo_atlas(), "right"), port=0).start()
    c = sim._Client(srv.port)
    try:
        c.command("stylus-pivot start")
        c.send([pyigtl.TransformMessage(P, device_name="StylusToReference")
                for P in pivot_poses(150, seed=5)])
        got = c.command("stylus-pivot stop")
        assert got[-1].string.startswith("ok stylus-pivot"), got[-1].string
    finally:
        c.close()
        srv.stop()


def test_cli_refuses_column_major_poses(tmp_path, capsys):
    """Transposed 4 x 4s (JSON) and column-major lines (text) once gave a zero tip, exit 0."""
    P = pivot_poses(seed=6).transpose(0, 2, 1)
    j = tmp_path / "poses.json"
    j.write_text(json.dumps(P.tolist()))
    f = tmp_path / "poses.txt"
    np.savetxt(f, P.reshape(len(P), 16))
    for path in (j, f):
        assert main(["calibrate", "stylus", str(path)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1, err
        assert "pose 0" in err and "column-major / transposed" in err
    ok = pivot_poses(20)
    ok[7, 3] = [0.0, 0.0, 1e-3, 1.0]  # one bad bottom row is named by its index
    with pytest.raises(KneenavError, match="pose 7 has bottom row"):
        calibrate_stylus(ok)
    mirrored = pivot_poses(20)
    mirrored[4, :3, 0] *= -1  # orthonormal but det -1: not a rotation
    with pytest.raises(KneenavError, match="not rigid.*first pose 4"):
        calibrate_stylus(mirrored)


@pytest.mark.parametrize("method", ["pivot", "sphere"])
def test_metres_or_inverted_poses_give_an_implausible_tip_length(method):
    P = pivot_poses(seed=7)
    metres = P.copy()
    metres[:, :3, 3] /= 1000.0  # a 0.155 mm "tip" with RMS 0.00 once passed
    with pytest.raises(KneenavError, match="outside the plausible 20-500 mm.*metres"):
        calibrate_stylus(metres, method)
    with pytest.raises(KneenavError, match="outside the plausible.*inverted"):
        calibrate_stylus(np.linalg.inv(P), method)  # tracker -> marker: tip and pivot swap
    assert abs(calibrate_stylus(P, method).tip_length_mm - np.linalg.norm(TIP)) < 0.5


def _tilt_with_spin(spin_deg, n=300, seed=0):
    """+-30 deg about x only plus +-``spin_deg`` about the stylus axis, 0.25 mm noise."""
    rng = np.random.default_rng(seed)
    base = Rotation.random(random_state=rng)
    out = np.empty((n, 4, 4))
    for k in range(n):
        rv = np.radians([30 * np.sin(2 * np.pi * k / n), 0, 0])
        spin = Rotation.from_rotvec(np.radians([0, 0, spin_deg * np.sin(2 * np.pi * k / 37)]))
        R = (Rotation.from_rotvec(rv) * spin * base).as_matrix()
        out[k] = np.eye(4)
        out[k, :3, :3] = R
        out[k, :3, 3] = PIVOT - R @ TIP + rng.normal(0, 0.25, 3)
    return out


@pytest.mark.parametrize("method", ["pivot", "sphere"])
def test_near_single_axis_tilt_is_refused_but_a_small_cone_is_not(method):
    # condition number ~55-65 (< 100) yet the tip's x came out 0.6 mm off: refused by spread
    with pytest.raises(KneenavError, match=r"single axis \(21\.\d deg RMS.*only 2\.\d deg"):
        calibrate_stylus(_tilt_with_spin(3.0), method)
    # accepted: about the least accepted range (~16 deg) and a generous cone; the sphere
    # fit of a 10 deg cone is accepted but ~6 mm short (a short arc), so only pivot's is held
    for cone, tol in ((10.0, 1.5 if method == "pivot" else 10.0), (30.0, 1.0)):
        c = calibrate_stylus(pivot_poses(cone_deg=cone, seed=8), method)
        assert np.linalg.norm(c.tip_offset - TIP) < tol, (cone, c.summary())
