"""The tracker link (``kneenav serve --tracker``): a pyigtl server plays PlusServer, a pyigtl
client plays 3D Slicer; the simulated surgery end to end, through a PLUS restart."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pyigtl
import pytest

from kneenav.navigation import NavigationSession
from kneenav.navigation import demo as sim
from kneenav.navigation.igtl import FEMUR_MARKER, STYLUS, NavigationServer
from kneenav.navigation.tracker import TrackerClient

#: a smaller protocol than the demo's (350 points): every check of the verdict still applies
REGIONS = {"anterior": 80, "patellar_groove": 30, "medial": 50, "lateral": 50,
           "posterior_medial_condyle": 40, "posterior_lateral_condyle": 40,
           "distal_medial_condyle": 30, "distal_lateral_condyle": 30}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tips(points) -> list[np.ndarray]:
    out = []
    for p in np.asarray(points, dtype=float):
        M = np.eye(4)
        M[:3, 3] = p
        out.append(M)
    return out


class _Plus:
    """pyigtl's server playing PlusServer: streams tool TRANSFORMs to the connected client."""

    def __init__(self, port: int):
        saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        self.srv = pyigtl.OpenIGTLinkServer(port=port, local_server=True)
        for s, h in saved.items():  # pyigtl installs its own; keep pytest's
            signal.signal(s, h)
        self.port = port

    def stream(self, device: str, matrices, batch: int = 50) -> None:
        """Send every pose; returns once all are written to the socket (pyigtl's queue
        holds at most 100, so wait on each batch)."""
        t0 = time.monotonic()
        while not self.srv.is_connected():
            assert time.monotonic() - t0 < 10, "the tracker link never connected"
            time.sleep(0.005)
        for i, M in enumerate(matrices):
            self.srv.send_message(pyigtl.TransformMessage(M, device_name=device),
                                  wait=i % batch == batch - 1 or i == len(matrices) - 1)

    def stop(self) -> None:
        self.srv.stop()


def _strings(replies, device="KneenavStatus"):
    return [m.string for m in replies if m.message_type == "STRING" and m.device_name == device]


@pytest.fixture()
def surgery(tmp_path):
    session = NavigationSession(sim.demo_atlas(), "right", tmp_path / "session.json")
    server = NavigationServer(session, port=0).start()
    plus = _Plus(_free_port())
    lines: list[str] = []
    link = TrackerClient(server, "127.0.0.1", plus.port, min_backoff_s=0.02, max_backoff_s=0.2,
                         log=lines.append).start()
    slicer = sim._Client(server.port)
    state = {"plus": plus}
    yield server, link, slicer, state, lines
    slicer.close()
    link.stop()
    state["plus"].stop()
    server.stop()
    session.close()


def test_simulated_surgery_through_plus_survives_a_plus_restart(surgery, tmp_path):
    server, link, slicer, state, lines = surgery
    patient = sim.simulated_patient(5)
    rng = np.random.default_rng(5)
    used = 0

    def stream(device, matrices):  # PLUS streams; wait until the link has fed them all
        nonlocal used
        state["plus"].stream(device, matrices)
        used += len(matrices)
        assert link.wait_for(lambda s: s.transforms == used), link.status()

    assert link.wait_for(lambda s: s.state == "connected")
    # kinematic hip centre from streamed femur-marker poses
    hip = patient.to_reference(patient.landmarks.hip_center[None])[0]
    slicer.command("pivot start")
    stream(FEMUR_MARKER, list(sim.circumduction_poses(hip, 200, 25.0, 0.3, rng)))
    hc = [m for m in slicer.command("pivot stop") if m.device_name == "HipCenter"]
    assert hc and np.linalg.norm(np.asarray(hc[0].positions[0]) - hip) < 2.0
    # landmarks: the stylus rests on each, Slicer says which
    for name, p in sim.digitize_landmarks(patient, 1.0, rng).items():
        stream(STYLUS, _tips([p]))
        assert _strings(slicer.command(f"landmark {name}")), name
    # a tool kneenav does not use is skipped, not answered with errors
    state["plus"].stream("StylusToTracker", [np.eye(4)] * 3)
    assert link.wait_for(lambda s: s.ignored == 3)
    pts = sim.digitize_regions(patient, REGIONS, 0.3, rng)
    for i, (region, P) in enumerate(pts.items()):
        assert _strings(slicer.command(f"collect {region}"))
        if i != 2:
            stream(STYLUS, _tips(P))
            continue
        # PLUS restarts mid-collection: what arrived stays, collection resumes
        half, plus_port = len(P) // 2, state["plus"].port
        stream(STYLUS, _tips(P[:half]))
        state["plus"].stop()
        assert link.wait_for(lambda s: s.state == "waiting" and s.drops == 1), link.status()
        status = _strings(slicer.command("status"))[-1]
        assert f"{region} {half}" in status and f"collecting {region}" in status, status
        assert f"tracker 127.0.0.1:{plus_port} waiting" in status, status  # Slicer sees it
        state["plus"] = _Plus(plus_port)
        assert link.wait_for(lambda s: s.connections == 2 and s.state == "connected")
        stream(STYLUS, _tips(P[half:]))
    status = _strings(slicer.command("status"))[-1]
    for region, P in pts.items():
        assert f"{region} {len(P)}" in status, status
    slicer.command("collect stop")
    replies = slicer.command("register")
    assert not _strings(replies, "KneenavError"), _strings(replies, "KneenavError")
    q = json.loads(_strings(replies, "KneenavQuality")[-1])
    assert q["accepted"], q
    T = [m.matrix for m in replies if m.device_name == "AtlasToReference"][-1]
    allp = np.vstack(list(pts.values()))
    d = sim.demo_atlas().surface.closest(sim.apply(np.linalg.inv(T), allp)).distances
    assert np.sqrt(np.mean(d**2)) < 1.25  # inter-subject RMS on the anatomy regions
    assert not _strings(replies, "KneenavError")
    st = link.status()
    assert (st.connections, st.drops, st.transforms, st.ignored, st.rejected) == \
        (2, 1, used, 3, 0), st
    assert any("lost 127.0.0.1" in x and "collection resumes" in x for x in lines), lines
    assert any("ignoring TRANSFORM 'StylusToTracker'" in x for x in lines), lines
    assert "2 connections, 1 drops" in st.summary()
    assert server.session.n_points == len(allp)


def _stylus_poses(tips, offset, rng, cone_deg=25.0) -> list[np.ndarray]:
    """Stylus marker poses (marker -> reference) whose tip ``offset`` is at each of ``tips``."""
    from scipy.spatial.transform import Rotation

    out = []
    for p in np.atleast_2d(tips):
        R = Rotation.from_rotvec(rng.normal(0, np.radians(cone_deg) / 2, 3)).as_matrix()
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = R, p - R @ offset
        out.append(M)
    return out


def test_kneenav_calibrates_the_plus_stylus_and_collects_with_it(tmp_path):
    """--stylus-marker-device: PLUS streams only the stylus marker; 'stylus-pivot' calibrates
    the tip and the marker poses then collect tips, through a PLUS restart."""
    session = NavigationSession(sim.demo_atlas(), "right", tmp_path / "s.json")
    server = NavigationServer(session, port=0).start()
    plus = _Plus(_free_port())
    link = TrackerClient(server, "127.0.0.1", plus.port, stylus_marker_device="StylusToReference",
                         min_backoff_s=0.02, max_backoff_s=0.2).start()
    slicer = sim._Client(server.port)
    rng = np.random.default_rng(3)
    offset = np.array([2.0, -1.0, -160.0])  # the tip in the marker frame
    try:
        assert _strings(slicer.command("stylus-pivot start"))
        plus.stream("StylusToReference", _stylus_poses(np.tile([10.0, 20.0, 30.0], (120, 1)),
                                                       offset, rng))
        assert link.wait_for(lambda s: s.transforms == 120)
        ok = _strings(slicer.command("stylus-pivot stop"))
        assert ok and "tip offset [2.00, -1.00, -160.00]" in ok[-1], ok
        assert _strings(slicer.command("collect anterior"))
        P = sim.digitize_regions(sim.simulated_patient(3), {"anterior": 30}, 0.3, rng)["anterior"]
        plus.stream("StylusToReference", _stylus_poses(P[:15], offset, rng))
        assert link.wait_for(lambda s: s.transforms == 135)
        plus.stop()
        assert link.wait_for(lambda s: s.drops == 1)
        plus = _Plus(plus.port)
        assert link.wait_for(lambda s: s.connections == 2 and s.state == "connected")
        plus.stream("StylusToReference", _stylus_poses(P[15:], offset, rng))
        assert link.wait_for(lambda s: s.transforms == 150)
        assert "anterior 30" in _strings(slicer.command("status"))[-1]
    finally:
        slicer.close()
        link.stop()
        plus.stop()
        server.stop()
    np.testing.assert_allclose(session.regions["anterior"], P, atol=1e-3)  # float32 wire
    session.close()


def test_kneenav_serve_tracker_command(tmp_path):
    """The command itself: PLUS streams, Slicer collects, the log says the link state."""
    plus = _Plus(_free_port())
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "kneenav", "serve", "--port", str(port), "--session",
         str(tmp_path / "s.json"), "--tracker", f"127.0.0.1:{plus.port}"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    slicer = None
    try:
        t0 = time.monotonic()
        while not plus.srv.is_connected():  # the tracker link connects once serving
            assert proc.poll() is None and time.monotonic() - t0 < 60, proc.stdout.read()
            time.sleep(0.02)
        slicer = sim._Client(port)
        assert _strings(slicer.command("collect anterior"))
        P = sim.digitize_regions(sim.simulated_patient(2), {"anterior": 40}, 0.3)["anterior"]
        plus.stream(STYLUS, _tips(P))
        deadline = time.monotonic() + 10
        while "anterior 40" not in (s := _strings(slicer.command("status"))[-1]):
            assert time.monotonic() < deadline, s  # the link feeds asynchronously
    finally:
        if slicer is not None:
            slicer.close()
        plus.stop()
        proc.send_signal(signal.SIGINT)
        try:
            out = proc.communicate(timeout=10)[0]
        except subprocess.TimeoutExpired:
            proc.kill()
            out = proc.communicate()[0]
    assert f"tracker: connected to 127.0.0.1:{plus.port} (connection 1)" in out, out
    assert "anterior: +" in out and "40 transforms used" in out, out
