"""Interoperability with the reference OpenIGTLink C++ library (the one PLUS and 3D Slicer
are built on): a "PlusServer" and a "Slicer" compiled against it (tests/igtl_cpp/) run the
simulated surgery with ``kneenav serve --tracker``; every message is decoded by the C++
library with its CRC checked. Skipped where the library (libopenigtlink-dev) or g++ is absent.
"""

from __future__ import annotations

import json
import queue
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from test_navigation_tracker import _tips

from kneenav.navigation import NavigationSession, igtl
from kneenav.navigation import demo as sim

SRC = Path(__file__).parent / "igtl_cpp"
INCLUDE_DIRS = (Path("/usr/include/openigtlink"), Path("/usr/local/include/igtl"),
                Path("/usr/local/include/openigtlink"))
REGIONS = {"anterior": 60, "patellar_groove": 25, "medial": 40, "lateral": 40,
           "posterior_medial_condyle": 30, "posterior_lateral_condyle": 30,
           "distal_medial_condyle": 25, "distal_lateral_condyle": 25}


@pytest.fixture(scope="module")
def programs(tmp_path_factory) -> dict:
    cxx = shutil.which("g++")
    if cxx is None:
        pytest.skip("no C++ compiler (g++) to build the OpenIGTLink interop programs")
    inc = next((d for d in INCLUDE_DIRS if (d / "igtlMessageBase.h").exists()), None)
    if inc is None:
        pytest.skip("the reference OpenIGTLink C++ library is not installed "
                    "(Debian/Ubuntu: apt-get install libopenigtlink-dev)")
    out = tmp_path_factory.mktemp("igtl_cpp")
    built = {}
    for name in ("plus_server", "slicer_client"):
        exe = out / name
        r = subprocess.run([cxx, "-O1", f"-I{inc}", f"-I{SRC}", str(SRC / f"{name}.cxx"), "-o",
                            str(exe), "-lOpenIGTLink"], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr  # the library is there: our sources must build
        built[name] = exe
    return built


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Program:
    """A line-oriented child process: commands on stdin, one line per answer on stdout."""

    def __init__(self, args):
        self.p = subprocess.Popen([str(a) for a in args], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: queue.Queue = queue.Queue()
        self.log: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self):
        for line in self.p.stdout:
            self.log.append(line.rstrip("\n"))
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def read(self, timeout=30.0) -> str:
        try:
            line = self.lines.get(timeout=timeout)
        except queue.Empty:
            raise AssertionError(f"{self.p.args[0]}: no answer in {timeout} s") from None
        assert line is not None, f"{self.p.args[0]} ended: {self.log}"
        return line

    def say(self, text: str) -> None:
        self.p.stdin.write(text + "\n")
        self.p.stdin.flush()

    def close(self, sig=None):
        if self.p.poll() is None:
            if sig is not None:
                self.p.send_signal(sig)
            else:
                try:
                    self.say("quit")
                except OSError:
                    pass
            try:
                self.p.wait(10)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()


class _Plus(_Program):
    def __init__(self, exe, port):
        super().__init__([exe, port])
        assert self.read() == "listening", self.log

    def stream(self, device: str, matrices) -> None:
        for M in matrices:
            self.say(f"T {device} " + " ".join(f"{x:.6f}" for x in np.asarray(M)[:3].ravel()))
        for _ in matrices:
            assert self.read().startswith("ok "), self.log[-3:]


class _Slicer(_Program):
    def command(self, text: str, verb="cmd") -> list[tuple[str, str, str]]:
        """Every message up to the command's status/error reply: (type, device, the rest)."""
        self.say(f"{verb} {text}")
        out = []
        while (line := self.read()) != "end":
            kind, dev, *rest = line.split(" ", 2)
            out.append((kind, dev, rest[0] if rest else ""))
        return out


def _text(replies, device="KneenavStatus"):
    return [r[2] for r in replies if r[0] == "STRING" and r[1] == device]


def _at(replies, p, tol=0.01) -> bool:
    """Whether an ``ok landmark NAME at [x, y, z]`` reply puts the landmark at ``p``."""
    for text in _text(replies):
        if " at [" in text:
            xyz = np.array(text.split(" at [")[1].rstrip("]").split(","), dtype=float)
            return bool(np.abs(xyz - p).max() < tol)
    return False


def _wait_status(slicer, needle: str, timeout=20.0) -> str:
    """Ask ``status`` until it says ``needle`` (the tracker link feeds asynchronously)."""
    deadline = time.monotonic() + timeout
    while needle not in (s := _text(slicer.command("status"))[-1]):
        assert time.monotonic() < deadline, s
    return s


def test_cpp_plus_and_cpp_slicer_run_the_surgery_with_kneenav_serve(programs, tmp_path):
    patient = sim.simulated_patient(8)
    rng = np.random.default_rng(8)
    plus_port, port = _free_port(), _free_port()
    plus = _Plus(programs["plus_server"], plus_port)
    serve = _Program([sys.executable, "-m", "kneenav", "serve", "--port", port, "--session",
                      tmp_path / "s.json", "--tracker", f"127.0.0.1:{plus_port}"])
    slicer = None
    received = []
    try:
        plus.say("accept")  # kneenav's tracker link connects once it serves
        assert plus.read(60) == "ok accepted", plus.log + serve.log
        slicer = _Slicer([programs["slicer_client"], "127.0.0.1", port])
        assert slicer.read() == "connected"

        def cmd(text):
            r = slicer.command(text)
            received.extend(r)
            return r

        # pivoting while the first region is collected: the region's count tells when the
        # link has passed every pose before it (one ordered stream)
        hip = patient.to_reference(patient.landmarks.hip_center[None])[0]
        pts = sim.digitize_regions(patient, REGIONS, 0.3, rng)
        regions = list(pts)
        cmd("pivot start")
        cmd(f"collect {regions[0]}")
        plus.stream("ReferenceToTracker", sim.circumduction_poses(hip, 150, 25.0, 0.3, rng))
        plus.say("S CommandReply <Command Status=\"SUCCESS\"/>")  # skipped by the link
        assert plus.read() == "ok"
        plus.stream("StylusTipToReference", _tips(pts[regions[0]]))
        _wait_status(slicer, f"{regions[0]} {len(pts[regions[0]])}")
        r = cmd("pivot stop")
        hc = [x for x in r if x[0] == "POINT" and x[1] == "HipCenter"]
        assert hc and "from 150 poses" in _text(r)[-1], r
        got = np.array(hc[0][2].split()[3:6], dtype=float)
        assert np.linalg.norm(got - hip) < 2.0
        cmd("collect stop")  # PLUS streams the stylus all the time: stop before landmarks
        # landmarks: half touched with the PLUS stylus, half sent as POINTs by "Slicer"
        for i, (name, p) in enumerate(sim.digitize_landmarks(patient, 1.0, rng).items()):
            if i % 2:
                r = slicer.command(f"landmark {name} {p[0]:.4f} {p[1]:.4f} {p[2]:.4f}", "point")
                received.extend(r)
                assert _at(r, p), r
                continue
            plus.stream("StylusTipToReference", _tips([p]))
            deadline = time.monotonic() + 20
            while not _at(cmd(f"landmark {name}"), p):  # until the link has passed this tip
                assert time.monotonic() < deadline, received[-3:]
        # the other regions; PLUS is restarted half-way through one of them
        for i, region in enumerate(regions[1:], 1):
            cmd(f"collect {region}")
            P = pts[region]
            if i != 3:
                plus.stream("StylusTipToReference", _tips(P))
                _wait_status(slicer, f"{region} {len(P)}")
                continue
            half = len(P) // 2
            plus.stream("StylusTipToReference", _tips(P[:half]))
            _wait_status(slicer, f"{region} {half}")
            plus.close()
            plus = _Plus(programs["plus_server"], plus_port)
            plus.say("accept")
            assert plus.read(30) == "ok accepted", plus.log
            plus.stream("StylusTipToReference", _tips(P[half:]))
            _wait_status(slicer, f"{region} {len(P)}")
        cmd("collect stop")
        r = cmd("register")
        r += cmd("status")  # anything the registration sends arrives before this reply
        assert _text(r, "KneenavQuality"), [x[:2] + (x[2][:300],) for x in r]
        q = json.loads(_text(r, "KneenavQuality")[-1])
        assert q["accepted"], q
        T = [x for x in r if x[0] == "TRANSFORM" and x[1] == "AtlasToReference"]
        assert T and [x for x in r if x[0] == "TRANSFORM" and x[1] == "ResectionToReference"]
        M = np.vstack([np.array(T[-1][2].split(), dtype=float).reshape(3, 4), [0, 0, 0, 1]])
        allp = np.vstack(list(pts.values()))
        d = sim.demo_atlas().surface.closest(sim.apply(np.linalg.inv(M), allp)).distances
        assert np.sqrt(np.mean(d**2)) < 1.25
        poly = [x for x in received if x[0] == "POLYDATA"]
        model = [x for x in poly if x[1] == "AtlasModel"]
        assert model, "the server advertises POLYDATA AtlasModel but sent none"
        n_points, n_polygons, n_strips, _, _, _, bad = (
            int(v) for v in model[-1][2].split()[:7])
        assert n_points > 1000 and n_polygons + n_strips > 1000 and bad == 0, model[-1]
        for dev in igtl.SCENE_DEVICES:  # all of what Slicer shows
            got = [x for x in received if x[1] == dev and x[0] in ("TRANSFORM", "POLYDATA")]
            assert got, f"{dev} was not received"
            if got[-1][0] == "POLYDATA":
                n, *_, bad = (int(v) for v in got[-1][2].split()[:7])
                assert n > 0 and bad == 0, got[-1]
        # a TRANSFORM from the "Slicer" side too: the stylus on the lateral epicondyle
        tip = patient.to_reference(patient.landmarks.lateral_epicondyle[None])[0]
        slicer.say("tip " + " ".join(f"{x:.4f}" for x in tip))
        assert slicer.read() == "sent"
        v = _text(cmd("verify"))[-1]
        assert "nearest landmark lateral_epicondyle" in v, v
    finally:
        if slicer is not None:
            slicer.close()
        plus.close()
        serve.close(signal.SIGINT)
    # every message the C++ library received decoded, CRC valid; none it cannot read
    assert not [x for x in received if x[0] in ("BADCRC", "OTHER")], received
    errors = [e for e in _text(received, "KneenavError") if "no stylus tip received yet" not in e]
    assert not errors, errors
    assert {x[0] for x in received} >= {"STRING", "TRANSFORM", "POINT"}
    log = "\n".join(serve.log)
    assert "tracker: connected to" in log and "(connection 2)" in log, log
    assert "ignoring STRING 'CommandReply'" in log, log
    with NavigationSession.open(tmp_path / "s.json", sim.demo_atlas()) as s:
        assert s.n_points == sum(len(P) for P in pts.values())


def test_the_cpp_checks_can_fail(programs):
    """The C++ "Slicer" flags a bad CRC and decodes a POLYDATA (points, cells, indices)."""
    import pyigtl

    from kneenav.navigation.polydata import PolyDataMessage

    listener = socket.create_server(("127.0.0.1", 0))
    slicer = _Slicer([programs["slicer_client"], "127.0.0.1", listener.getsockname()[1]])
    try:
        conn, _ = listener.accept()
        assert slicer.read() == "connected"
        slicer.say("cmd status")
        pts = np.array([[0, 0, 0], [10, 0, 0], [0, 20, 0], [0, 0, 30]], dtype=float)
        tris = np.array([3, 0, 1, 2, 3, 0, 1, 3, 3, 0, 2, 3, 3, 1, 2, 9])  # 9: a bad index
        poly = PolyDataMessage(points=pts, polygons=tris, device_name="AtlasModel").pack()
        bad = bytearray(pyigtl.StringMessage("ok status: x", device_name="KneenavStatus").pack())
        bad[-1] ^= 1
        conn.sendall(poly + bytes(bad))
        got = [slicer.read() for _ in range(3)]
        assert got[0] == "POLYDATA AtlasModel 4 4 0 0 0 0 1 0 10 0 20 0 30", got
        assert got[1:] == ["BADCRC STRING KneenavStatus", "end"], got
        conn.close()
    finally:
        slicer.close()
        listener.close()
