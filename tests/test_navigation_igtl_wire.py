"""The wire side of the navigation server: a run of tracker TRANSFORMs parsed at once gives
exactly what the message-by-message path gives, and leaves every other message to it."""

from __future__ import annotations

import os
import socket
import struct
import time

import numpy as np
import pyigtl
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pyigtl.messages import CRC64

from kneenav.navigation import NavigationSession
from kneenav.navigation import demo as sim
from kneenav.navigation.igtl import NavigationServer
from kneenav.navigation.igtl_transport import TRANSFORM_BATCH
from kneenav.navigation.igtl_wire import MIN_RUN, TransformBatch, _Reader, parse_header


def _tip(p, device="StylusTipToReference", ts=1234.5) -> bytes:
    M = np.eye(4)
    M[:3, 3] = p
    return pyigtl.TransformMessage(M, device_name=device, timestamp=ts).pack()


def _cmd(text: str) -> bytes:
    return pyigtl.StringMessage(text, device_name="C").pack()


def _raw(mtype: str, device: bytes, body: bytes, version: int = 1, crc=None) -> bytes:
    return struct.pack("> H 12s 20s II Q Q", version, mtype.encode(), device, 77, 2**31,
                       len(body), CRC64(body) if crc is None else crc) + body


class _Socket:
    """Hands out the stream in the given chunk sizes, then times out (nothing more)."""

    def __init__(self, data: bytes, chunks=(65536,)):
        self.data, self.chunks, self.i, self.pos = data, list(chunks), 0, 0

    def recv(self, n: int) -> bytes:
        if self.pos >= len(self.data):
            raise TimeoutError
        k = min(n, self.chunks[self.i % len(self.chunks)])
        self.i += 1
        out = self.data[self.pos:self.pos + k]
        self.pos += len(out)
        return out


def _one_by_one(reader: _Reader, header: bytes) -> list:
    h = parse_header(header)
    body = reader.read(h.body_size)
    if h.version == 1 and h.message_type == "TRANSFORM" and h.body_size == 48 \
            and CRC64(body) == h.crc:
        return [("T", h.device_name, h.timestamp, body)]
    return [("other", h.message_type, h.device_name, body)]


def _read_all(data: bytes, bulk: bool, chunks=(65536,)) -> list:
    """Every message of the stream, read as the server's connection handler reads."""
    reader = _Reader(_Socket(data, chunks), lambda: False, 5.0)
    out: list = []
    while True:
        run: list = []
        if bulk and reader.take_transforms(run, TRANSFORM_BATCH):
            out += [("T", *r) for r in run]
            continue
        try:
            header = reader.read(58, idle_ok=True)
        except TimeoutError:
            return out
        out += _one_by_one(reader, header)


def _buffered(data: bytes) -> _Reader:
    reader = _Reader(_Socket(b""), lambda: False, 5.0)
    reader.buf = bytearray(data)  # as if received
    return reader


#: messages a stream is made of: tracker tips, other devices, what the bulk path must leave
PIECES = {
    "tip": lambda i: _tip([i, -i, 0.5 * i], ts=1000.0 + i / 7),
    "marker": lambda i: _tip([1, 2, 3], device="ReferenceToTracker"),
    "padded name": lambda i: _raw("TRANSFORM", b"Stylus \0\0\0", _tip([i, 0, 0])[58:]),
    "command": lambda i: pyigtl.StringMessage(f"collect anterior {i}", device_name="C").pack(),
    "bad CRC": lambda i: _raw("TRANSFORM", b"StylusTipToReference", bytes(48), crc=5),
    "version 2": lambda i: _raw("TRANSFORM", b"Stylus", bytes(48), version=2),
    "spaced type": lambda i: _raw("TRANSFORM ", b"Stylus", bytes(48)),
    "other body size": lambda i: _raw("TRANSFORM", b"Stylus", bytes(52)),
    "unknown type": lambda i: _raw("FOO", b"x", b"abc"),
    "non-UTF-8 name": lambda i: _raw("TRANSFORM", b"\xff\xfeStylus", _tip([0, i, 0])[58:]),
}


def test_a_burst_is_parsed_at_once_exactly_as_one_by_one():
    tips = b"".join(_tip([i, 2 * i, -i], ts=5.0 + i / 3) for i in range(1000))
    got = _read_all(tips, bulk=True)
    assert got == _read_all(tips, bulk=False)
    assert len(got) == 1000 and got[-1][1] == "StylusTipToReference"
    assert got[3][2] == 5.0 + 3 / 3 and np.frombuffer(got[7][3], ">f4")[9] == 7.0


#: valid tracker TRANSFORMs the bulk path takes (names decoded as parse_header does)
TAKEN = ("tip", "marker", "padded name", "non-UTF-8 name")


@pytest.mark.parametrize("piece", [p for p in PIECES if p not in TAKEN])
def test_the_bulk_path_stops_before_what_it_must_leave(piece):
    before = b"".join(PIECES["tip"](i) for i in range(20))
    data = before + PIECES[piece](3) + before
    reader = _buffered(data)
    run: list = []
    assert reader.take_transforms(run, 1000) == 20  # not one past the odd message
    assert reader.take_transforms(run, 1000) == 0 and len(run) == 20
    assert _read_all(data, True) == _read_all(data, False)


@pytest.mark.parametrize("piece", TAKEN)
def test_the_bulk_path_takes_every_version_1_transform(piece):
    data = b"".join(PIECES["tip"](i) for i in range(9)) + PIECES[piece](3)
    run: list = []
    assert _buffered(data).take_transforms(run, 1000) == 10
    assert run[-1][0] == parse_header(PIECES[piece](3)[:58]).device_name


def test_a_short_or_partial_run_is_left_to_the_one_by_one_path():
    tips = b"".join(PIECES["tip"](i) for i in range(MIN_RUN + 3))
    reader = _buffered(tips[:-10])
    run: list = []
    assert reader.take_transforms(run, MIN_RUN - 1) == 0  # fewer than MIN_RUN wanted
    assert reader.take_transforms(run, 1000) == MIN_RUN + 2  # the torn last one stays
    assert len(reader.buf) - reader.pos == len(PIECES["tip"](0)) - 10


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(sorted(PIECES)), st.integers(1, 40)), max_size=12),
       st.lists(st.integers(1, 3000), min_size=1, max_size=5))
def test_any_stream_in_any_chunks_reads_the_same_both_ways(runs, chunks):
    data = b"".join(PIECES[p](i) for p, n in runs for i in range(n))
    assert _read_all(data, True, chunks) == _read_all(data, False, chunks)


def test_replies_are_not_held_back_by_nagle(tmp_path):
    """Regression: the registration waited 2-6 ms behind the replies sent just before it
    (Nagle's algorithm on the server's sockets); they are sent with TCP_NODELAY."""
    srv = NavigationServer(NavigationSession(sim.demo_atlas(), "right"), port=0).start()
    try:
        with socket.create_connection(("127.0.0.1", srv.port)) as sock:
            sock.sendall(pyigtl.StringMessage("status", device_name="C").pack())
            sock.settimeout(10)
            assert sock.recv(58)
            (conn,) = srv._srv._conns
            assert conn.sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)
    finally:
        srv.stop()


def test_messages_arriving_during_a_pass_share_its_fsync(tmp_path, monkeypatch):
    s = NavigationSession(sim.demo_atlas(), "right", tmp_path / "s.json")
    nav = NavigationServer(s, port=0)
    sent: list = []
    nav._srv = type("Srv", (), {"send_message": lambda self, m, wait=True: sent.append(m)})()
    syncs: list = []
    real = os.fdatasync
    monkeypatch.setattr(os, "fdatasync", lambda fd: (syncs.append(fd), real(fd)))
    later = [TransformBatch([("StylusTipToReference", 0.0, _tip([k, j, 0])[58:])
                             for j in range(5)]) for k in range(4)]
    handle = nav._transforms

    def arriving(items):  # each batch handled: the next one has arrived meanwhile
        if later:
            nav._inbox.put(later.pop(0))
        return handle(items)

    monkeypatch.setattr(nav, "_transforms", arriving)
    for m in (pyigtl.StringMessage("collect anterior", device_name="C"),
              TransformBatch([("StylusTipToReference", 0.0, _tip([9, 9, 9])[58:])])):
        nav._inbox.put(m)
    nav._pass()
    assert s.n_points == 21 and nav._inbox.empty()
    assert len(syncs) == 1  # one commit for the burst, before the one reply
    assert [m.string for m in sent] == ["ok collect: anterior (0 points so far)"]
    s.close()


def test_a_pass_stops_taking_messages_after_a_register(tmp_path, monkeypatch):
    s = NavigationSession(sim.demo_atlas(), "right")
    nav = NavigationServer(s, port=0)
    sent: list = []
    nav._srv = type("Srv", (), {"send_message": lambda self, m, wait=True: sent.append(m)})()
    register = s.register

    def arriving():  # 'status' arrives while the registration runs
        nav._inbox.put(pyigtl.StringMessage("status", device_name="C"))
        return register()

    monkeypatch.setattr(s, "register", arriving)
    nav._inbox.put(pyigtl.StringMessage("register", device_name="C"))
    nav._pass()
    assert [m.string.split(":")[0] for m in sent] == ["error register"]  # too few points
    assert nav._inbox.qsize() == 1  # left to the next pass: the replies went out first
    nav._pass()
    assert sent[-1].string.startswith("ok status")


def test_a_client_that_never_reads_its_replies_is_still_read(tmp_path):
    """Regression (noted in stop 19): a reply that could not be sent (the client takes none:
    a tracker bridge that only streams) closed the connection, and the points it went on
    streaming were lost. Now nothing more is sent to it, and it is still read."""
    s = NavigationSession(sim.demo_atlas(), "right")
    srv = NavigationServer(s, port=0).start()
    try:
        with socket.create_connection(("127.0.0.1", srv.port)) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            sock.sendall(_cmd("collect anterior"))
            t0 = time.time()
            while not srv._srv._conns and time.time() - t0 < 10:
                time.sleep(0.01)
            (conn,) = srv._srv._conns
            conn.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
            sock.sendall(_cmd("status") * 3000)  # ~0.5 MB of replies it never reads
            t0 = time.time()
            while conn.writable and time.time() - t0 < 30:
                time.sleep(0.05)
            assert not conn.writable and conn.open  # no more replies; still read
            tips = np.arange(60.0).reshape(20, 3)
            sock.sendall(b"".join(_tip(p) for p in tips) + _cmd("collect stop"))
            t0 = time.time()
            while s.n_points < 20 and time.time() - t0 < 30:
                time.sleep(0.05)
            assert np.allclose(s.regions["anterior"], tips, atol=1e-4)
    finally:
        srv.stop()


def _answers_status(port: int) -> bytes:
    """The first reply header a server on ``port`` sends to ``status``."""
    with socket.create_connection(("127.0.0.1", port)) as sock:
        sock.sendall(_cmd("status"))
        sock.settimeout(10)
        return sock.recv(58)


def test_a_warmed_up_server_records_nothing_and_starts_even_if_warming_fails(tmp_path,
                                                                           monkeypatch):
    """``kneenav serve`` warms up (the method once, in the worker) before it listens: a fresh
    server's first registration had cost 363 ms against 23 ms for the next ones."""
    s = NavigationSession(sim.demo_atlas(), "right", tmp_path / "s.json")
    before = (s.revision, s.n_points, s.registration, dict(s.landmarks))
    logged: list = []
    srv = NavigationServer(s, port=0, warm_up=True, log=logged.append).start()
    try:
        assert any(line.startswith("warmed up in") for line in logged)
        assert (s.revision, s.n_points, s.registration, dict(s.landmarks)) == before
        assert _answers_status(srv.port)
    finally:
        srv.stop()
    s.close()

    def broken():
        raise RuntimeError("no warm-up today")

    s2 = NavigationSession(sim.demo_atlas(), "right")
    monkeypatch.setattr(s2, "warm_up", broken)
    srv = NavigationServer(s2, port=0, warm_up=True).start()
    try:
        assert _answers_status(srv.port)
    finally:
        srv.stop()
