"""A burst of tracker TRANSFORMs written at once is taken whole and in order: regions
switched by commands in the middle of the stream, NaN tips answered, a connection closed
right after the burst loses nothing."""

from __future__ import annotations

import socket
import time

import numpy as np
import pyigtl

from kneenav.navigation import NavigationSession
from kneenav.navigation import demo as sim
from kneenav.navigation.igtl import NavigationServer


def _tip(p, device="StylusTipToReference") -> bytes:
    M = np.eye(4)
    M[:3, 3] = p
    return pyigtl.TransformMessage(M, device_name=device).pack()


def _cmd(text) -> bytes:
    return pyigtl.StringMessage(text, device_name="Cmd").pack()


def test_a_burst_is_taken_whole_and_in_order(tmp_path):
    s = NavigationSession(sim.demo_atlas(), "right", tmp_path / "s.json")
    srv = NavigationServer(s, port=0).start()
    try:
        rng = np.random.default_rng(0)
        A, M = rng.normal(0, 30, (700, 3)), rng.normal(0, 30, (300, 3))
        nan = np.array([np.nan, 0.0, 0.0])
        data = (_cmd("collect anterior") + b"".join(_tip(p) for p in A[:400]) + _tip(nan)
                + b"".join(_tip(p) for p in A[400:])
                + _tip([1.0, 2.0, 3.0], "ReferenceToTracker")  # not pivoting: ignored
                + _cmd("collect medial") + b"".join(_tip(p) for p in M))
        with socket.create_connection(("127.0.0.1", srv.port)) as sock:
            sock.sendall(data)
            # the sending side closed at once: what arrived whole still counts. (A close()
            # with the server's replies unread makes the kernel answer with a reset, which
            # may discard bytes the server has not read yet: TCP's rule, not the server's.
            # The test closed that way and failed once in CI, 617 of 700 points read.)
            sock.shutdown(socket.SHUT_WR)
            sock.settimeout(30.0)
            while sock.recv(65536):  # the replies, until the server ends the connection
                pass
        t0 = time.time()
        while s.n_points < 1000 and time.time() - t0 < 30:
            time.sleep(0.05)
        assert np.allclose(s.regions["anterior"], A, atol=1e-4)  # float32 on the wire
        assert np.allclose(s.regions["medial"], M, atol=1e-4)
        assert np.allclose(srv.tip, M[-1], atol=1e-4)
    finally:
        srv.stop()
    again = NavigationSession.open(tmp_path / "s.json", sim.demo_atlas())
    assert again.n_points == 1000
    again.close()


def test_a_nan_tip_in_a_burst_is_answered(tmp_path):
    srv = NavigationServer(NavigationSession(sim.demo_atlas(), "right"), port=0).start()
    c = sim._Client(srv.port)
    try:
        c.command("collect lateral")
        c.send([pyigtl.TransformMessage(np.eye(4), device_name="StylusTipToReference")] * 5)
        M = np.eye(4)
        M[2, 3] = np.inf
        c.send([pyigtl.TransformMessage(M, device_name="StylusTipToReference")])
        assert "contains NaN or inf" in c.wait(("KneenavError",))[-1].string
        st = c.command("status")[-1].string
        assert "lateral 5" in st, st
    finally:
        c.close()
        srv.stop()
