"""The OpenIGTLink server with real pyigtl clients over loopback: a simulated surgery that
survives a server crash (kill -9) and every error answered over the wire."""

from __future__ import annotations

import json
import signal
import socket
import struct
import subprocess
import sys
import time
from types import SimpleNamespace

import numpy as np
import pyigtl
import pytest
from pyigtl.messages import CRC64

from kneenav.navigation import NavigationSession
from kneenav.navigation import demo as sim
from kneenav.navigation.igtl import SCENE_DEVICES, NavigationServer


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_cli(port, session_file):
    p = subprocess.Popen(
        [sys.executable, "-m", "kneenav", "serve", "--port", str(port), "--session",
         str(session_file)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    t0 = time.time()
    while time.time() - t0 < 60:
        if p.poll() is not None:
            raise AssertionError(p.stdout.read())
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return p
        time.sleep(0.1)
    p.kill()
    raise AssertionError("server did not start")


def _strings(replies, device):
    return [m.string for m in replies if m.device_name == device]


def test_simulated_surgery_over_igtl_survives_a_crash(tmp_path):
    atlas = sim.demo_atlas()
    patient = sim.simulated_patient(11)
    rng = np.random.default_rng(11)
    f = tmp_path / "session.json"
    port = _free_port()
    proc = _start_cli(port, f)
    client = None
    try:
        # a second server on the same session file is refused (it would overwrite it)
        second = subprocess.run(
            [sys.executable, "-m", "kneenav", "serve", "--port", str(_free_port()),
             "--session", str(f)], capture_output=True, text=True, timeout=120)
        assert second.returncode == 2, second
        assert f"is in use by another kneenav process (pid {proc.pid})" in second.stderr, second
        client = sim._Client(port)
        # kinematic hip centre, 0.3 mm marker noise
        hip = patient.to_reference(patient.landmarks.hip_center[None])[0]
        client.command("pivot start")
        poses = sim.circumduction_poses(hip, 250, 25.0, 0.3, rng)
        client.send([pyigtl.TransformMessage(P, device_name="ReferenceToTracker") for P in poses])
        replies = client.command("pivot stop")
        hc = [m for m in replies if m.device_name == "HipCenter"]
        assert hc and np.linalg.norm(np.asarray(hc[0].positions[0]) - hip) < 2.0
        for name, p in sim.digitize_landmarks(patient, 1.0, rng).items():
            client.stylus([p])
            assert _strings(client.command(f"landmark {name}"), "KneenavStatus")
        pts = sim.digitize_regions(patient, sim.DEMO_REGIONS, 0.3, rng)
        assert sum(len(P) for P in pts.values()) == 1000
        names = list(pts)
        for region in names[:4]:
            client.command(f"collect {region}")
            client.stylus(pts[region])
        status = _strings(client.command("status"), "KneenavStatus")[-1]
        assert "anterior 250" in status
        # crash: kill -9 mid-way, then reopen the same session file
        client.close()
        client = None
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        with NavigationSession.open(f, atlas) as before:  # holds the file until closed
            assert before.n_points == sum(len(pts[r]) for r in names[:4])
        proc = _start_cli(port, f)
        client = sim._Client(port)
        status = _strings(client.command("status"), "KneenavStatus")[-1]
        assert "anterior 250" in status and "hip_center" in status
        for region in names[4:]:
            client.command(f"collect {region}")
            client.stylus(pts[region])
        replies = client.command("register")
        assert not _strings(replies, "KneenavError"), replies
        T = [m.matrix for m in replies if m.device_name == "AtlasToReference"][-1]
        assert [m for m in replies if m.device_name == "ResectionToReference"]
        q = json.loads(_strings(replies, "KneenavQuality")[-1])
        assert q["accepted"], q
        allp = np.vstack(list(pts.values()))
        d = atlas.surface.closest(sim.apply(np.linalg.inv(T), allp)).distances
        assert np.sqrt(np.mean(d**2)) < 1.25  # inter-subject RMS on the anatomy regions
        assert _strings(client.command("save"), "KneenavStatus")
    finally:
        if client is not None:
            client.close()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:  # reaped too: a killed, unreaped server holds the file
            proc.kill()
            proc.wait(10)
    final = NavigationSession.open(f, atlas)
    assert final.n_points == 1000 and final.registration is not None


def _raw(sock, mtype: str, device: str, body: bytes, crc=None) -> None:
    head = struct.pack("> H 12s 20s II Q Q", 1, mtype.encode(), device.encode(), 0, 0,
                       len(body), CRC64(body) if crc is None else crc)
    sock.sendall(head + body)


def _raw_reply(sock, timeout=5.0) -> str:
    sock.settimeout(timeout)
    buf = b""
    while len(buf) < 58:
        buf += sock.recv(58 - len(buf))
    f = pyigtl.MessageBase.parse_header(buf)
    body = b""
    while len(body) < f["body_size"]:
        body += sock.recv(f["body_size"] - len(body))
    m = pyigtl.MessageBase.create_message(f["message_type"])
    m.unpack(f, body)
    return m.string


@pytest.fixture()
def server(tmp_path):
    atlas = sim.demo_atlas()
    s = NavigationSession(atlas, "right", tmp_path / "s.json")
    srv = NavigationServer(s, port=0).start()
    yield srv
    srv.stop()


def test_every_wire_error_is_answered_and_the_server_keeps_running(server):
    c = sim._Client(server.port)
    try:
        def err(text):
            r = c.command(text)
            e = _strings(r, "KneenavError")
            assert e, (text, [m.string for m in r if m.message_type == "STRING"])
            return e[-1]

        assert "unknown region" in err("collect tibia")
        assert "usage" in err("collect")
        assert "unknown command" in err("dance")
        assert "no stylus tip" in err("landmark knee_center")
        assert "unknown landmark" in err("landmark nose 1 2 3")
        assert "numbers" in err("landmark knee_center a b c")
        assert "pivot stop without pivot start" in err("pivot stop")
        assert "usage" in err("pivot sideways")
        assert "at least 30" in err("register")
        assert "no stylus tip" in err("verify")  # no StylusTipToReference received yet
        c.command("pivot start")
        r = c.command("pivot stop")
        assert "at least 10" in _strings(r, "KneenavError")[-1]
        # NaN stylus tip, a POINT without region, a POINT in an unknown region
        M = np.eye(4)
        M[0, 3] = np.nan
        c.send([pyigtl.TransformMessage(M, device_name="StylusTipToReference")])
        assert "NaN" in c.wait(("KneenavError",))[-1].string
        c.send([pyigtl.PointMessage(positions=[[1.0, 2.0, 3.0]], device_name="Stylus")])
        assert "without a region" in c.wait(("KneenavError",))[-1].string
        c.send([pyigtl.PointMessage(positions=[[1.0, 2.0, 3.0]], groups=["tibia"],
                                    device_name="Stylus")])
        assert "unknown region" in c.wait(("KneenavError",))[-1].string
        c.send([pyigtl.TransformMessage(np.eye(4), device_name="Needle")])
        assert "unexpected TRANSFORM" in c.wait(("KneenavError",))[-1].string
        c.stylus([[1.0, 2.0, 3.0]])  # a tip now, but no registration
        assert "not registered" in err("verify")
        # POINT messages with a region group are collected; landmark group sets a landmark
        c.send([pyigtl.PointMessage(positions=np.zeros((3, 3)) + 1.0, groups="anterior",
                                    device_name="Stylus"),
                pyigtl.PointMessage(positions=[[4.0, 5.0, 6.0]], names=["knee_center"],
                                    groups=["landmark"], device_name="Stylus")])
        assert "knee_center" in c.wait(("KneenavStatus",))[-1].string
        st = _strings(c.command("status"), "KneenavStatus")[-1]
        assert "anterior 3" in st and "knee_center" in st
        # malformed bytes on a second, raw connection
        with socket.create_connection(("127.0.0.1", server.port)) as raw:
            body = b"\x00\x03\x00\x05hello"
            _raw(raw, "STRING", "Cmd", body, crc=12345)
            assert "CRC" in _raw_reply(raw)
            _raw(raw, "FOOBAR", "Dev", b"xyz")
            assert "unsupported message type" in _raw_reply(raw)
            _raw(raw, "TRANSFORM", "StylusTipToReference", b"\x00" * 10)
            assert "malformed" in _raw_reply(raw)
        assert "ok reset" in _strings(c.command("reset"), "KneenavStatus")[-1]
        assert "ok status" in _strings(c.command("status"), "KneenavStatus")[-1]
        assert "ok save" in _strings(c.command("save"), "KneenavStatus")[-1]
    finally:
        c.close()


def test_internal_errors_are_answered_and_the_server_keeps_serving(server, monkeypatch):
    c = sim._Client(server.port)
    try:
        # an exception escaping handle() ends one worker pass, not the server
        real = server.handle
        calls = []

        def boom(message, flush=True):
            if not calls:
                calls.append(message)
                raise RuntimeError("injected")
            return real(message, flush)

        monkeypatch.setattr(server, "handle", boom)
        c.send([pyigtl.StringMessage("status", device_name="Cmd")])
        e = c.wait(("KneenavError",))[-1].string
        assert e.startswith("error server: internal error RuntimeError: injected"), e
        assert "ok status" in _strings(c.command("status"), "KneenavStatus")[-1]
        # the session file cannot be written while points are flushed: answered, not fatal
        def disk_full(region, points):
            raise OSError(28, "No space left on device")

        monkeypatch.setattr(server.session, "add_points", disk_full)
        c.send([pyigtl.PointMessage(positions=[[1.0, 2.0, 3.0]], groups="anterior",
                                    device_name="Stylus")])
        e = c.wait(("KneenavError",))[-1].string
        assert "error collect anterior (1 points): internal error OSError" in e, e
        monkeypatch.undo()
        assert "ok status" in _strings(c.command("status"), "KneenavStatus")[-1]
    finally:
        c.close()


def _msg(mtype, **kw):
    return SimpleNamespace(message_type=mtype, device_name=kw.pop("device_name", "Dev"), **kw)


def test_handle_answers_malformed_messages_without_raising():
    srv = NavigationServer(NavigationSession(sim.demo_atlas(), "right"))
    # the confirmed trigger: positions that are not N x 3 (ValueError from reshape before)
    r = srv.handle(_msg("POINT", positions=[[1.0, 2.0]], groups="anterior", names=None))
    assert [m.device_name for m in r] == ["KneenavError"]
    assert "positions must be N x 3" in r[0].string and "(1, 2)" in r[0].string
    r = srv.handle(_msg("POINT", positions=[[1, 2, 3], [4, 5]], groups=None, names=None))
    assert "not numbers" in r[0].string
    r = srv.handle(_msg("POINT", positions=np.zeros((2, 3)), groups=["anterior"], names=None))
    assert "1 items for 2 points" in r[0].string
    # a string group applies to every point (not one character per point)
    assert srv.handle(_msg("POINT", positions=np.ones((4, 3)), groups="medial", names=None)) == []
    assert len(srv.session.regions["medial"]) == 4
    # a non-4x4 TRANSFORM is a shape error, a NaN one a NaN error
    r = srv.handle(_msg("TRANSFORM", device_name="StylusTipToReference", matrix=np.eye(3)))
    assert "must be a 4 x 4 matrix, got shape (3, 3)" in r[0].string
    assert "NaN" not in r[0].string
    M = np.eye(4)
    M[1, 3] = np.inf
    r = srv.handle(_msg("TRANSFORM", device_name="StylusTipToReference", matrix=M))
    assert "contains NaN or inf" in r[0].string
    # anything unexpected becomes an error STRING; the traceback goes to the log
    logged = []
    srv.log = logged.append
    class Bad:
        message_type = "TRANSFORM"
        device_name = "StylusTipToReference"

        @property
        def matrix(self):
            raise RuntimeError("broken message object")

    r = srv.handle(Bad())
    assert r[-1].string.startswith("error receive: internal error RuntimeError: broken")
    assert any("Traceback" in t and "broken message object" in t for t in logged)


def _session_with_points(regions):
    patient = sim.simulated_patient(5)
    rng = np.random.default_rng(5)
    s = NavigationSession(sim.demo_atlas(), "right")
    sim.simulate_digitization(s, patient, rng, regions)
    return s


def test_register_sends_transforms_only_when_accepted():
    regions = dict(sim.DEMO_REGIONS)
    del regions["posterior_lateral_condyle"]  # a required region: the fit is good but rejected
    srv = NavigationServer(_session_with_points(regions))
    r = srv.handle(_msg("STRING", string="register"))
    assert [m.device_name for m in r] == ["KneenavQuality", "KneenavError"]
    q = json.loads(r[0].string)
    assert not q["accepted"] and q["missing_regions"] == ["posterior_lateral_condyle"]
    assert r[1].string.startswith("error register: registration rejected, no transforms sent")
    assert "missing regions: posterior_lateral_condyle" in r[1].string
    # accepted: the registration first, then the resection plane, quality and status
    srv = NavigationServer(_session_with_points(sim.DEMO_REGIONS))
    r = srv.handle(_msg("STRING", string="register"))
    assert [m.device_name for m in r] == ["AtlasToReference", *SCENE_DEVICES,
                                          "KneenavQuality", "KneenavStatus"]
    assert json.loads(r[-2].string)["accepted"]
    assert np.allclose(r[0].matrix, srv.session.atlas_to_patient())


def test_server_binds_localhost_and_refuses_a_busy_port(server):
    assert server._srv.server_address[0] == "127.0.0.1"
    other = NavigationServer(server.session, port=server.port)
    with pytest.raises(sim.KneenavError, match="cannot listen"):
        other.start()
