"""The OpenIGTLink server under faults: malformed, truncated, oversized, wrong-CRC, non-ASCII,
unknown-type and random-byte messages, many clients and abrupt disconnects (raw sockets to
127.0.0.1). After every batch the server still answers ``status``; memory stays bounded."""

from __future__ import annotations

import gc
import socket
import struct
import threading
import time
import tracemalloc

import numpy as np
import pyigtl
import pytest
from pyigtl.messages import CRC64

from kneenav.navigation import NavigationSession, igtl, igtl_transport
from kneenav.navigation import demo as sim
from kneenav.navigation.igtl import NavigationServer
from kneenav.navigation.igtl_transport import safe_text

_HEAD = struct.Struct("> H 12s 20s II Q Q")


def _raw(mtype, device, body: bytes, crc=None, size=None, version=1) -> bytes:
    mtype = mtype if isinstance(mtype, bytes) else mtype.encode()
    device = device if isinstance(device, bytes) else device.encode("utf-8")
    return _HEAD.pack(version, mtype, device, 0, 0, len(body) if size is None else size,
                      CRC64(body) if crc is None else crc) + body


def _string_body(text: str, encoding: int = 106) -> bytes:
    data = text.encode("utf-8")
    return struct.pack("> H H", encoding, len(data)) + data


def _cmd(text: str, device="Cmd") -> bytes:
    return _raw("STRING", device, _string_body(text))


class _Peer:
    """A raw client connection whose replies (device, text) a thread collects."""

    def __init__(self, port):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=10)
        self.replies: list = []
        self.closed = threading.Event()
        self.cond = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _exact(self, n):
        buf = b""
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                raise ConnectionError
            buf += chunk
        return buf

    def _read(self):
        try:
            while True:
                f = pyigtl.MessageBase.parse_header(self._exact(58))
                body = self._exact(f["body_size"])
                m = pyigtl.MessageBase.create_message(f["message_type"])
                m.unpack(f, body)
                with self.cond:
                    self.replies.append((m.device_name, getattr(m, "string", None)))
                    self.cond.notify_all()
        except (OSError, ConnectionError):
            pass
        finally:
            self.closed.set()
            with self.cond:
                self.cond.notify_all()

    def send(self, data: bytes):
        self.sock.sendall(data)

    def wait(self, n: int, timeout=30.0) -> list:
        """The first n replies (fails if they do not come)."""
        with self.cond:
            self.cond.wait_for(lambda: len(self.replies) >= n or self.closed.is_set(), timeout)
            assert len(self.replies) >= n, (n, self.replies)
            return self.replies[:n]

    def status(self, timeout=30.0) -> str:
        """Send ``status``; its reply (replies to other clients' commands may come first:
        the server sends every reply to every client)."""
        k = len(self.replies)
        self.send(_cmd("status"))

        def reply():
            return next((t for d, t in self.replies[k:] if d == "KneenavStatus"
                         and t.startswith("ok status")), None)

        with self.cond:
            self.cond.wait_for(lambda: reply() is not None or self.closed.is_set(), timeout)
            assert reply() is not None, self.replies[k:]
            return reply()

    def close(self):
        self.sock.close()


@pytest.fixture()
def server(tmp_path):
    s = NavigationSession(sim.demo_atlas(), "right", tmp_path / "s.json")
    srv = NavigationServer(s, port=0).start()
    srv._srv.body_timeout_s = 0.5
    yield srv
    srv.stop()
    s.close()


def _answers_status(server) -> str:
    p = _Peer(server.port)
    try:
        return p.status()
    finally:
        p.close()


def test_non_ascii_replies_arrive_and_the_batch_goes_on(server):
    p = _Peer(server.port)
    point = pyigtl.PointMessage(positions=[[1.0, 2.0, 3.0]], groups="anterior",
                                device_name="Stylus").pack()
    ge = pyigtl.PointMessage(positions=[[1.0, 2.0, 3.0]], groups="gé", device_name="Stylus")
    batch = [_cmd("collect café"), pyigtl.TransformMessage(np.eye(4), device_name="é").pack(),
             ge.pack(), _cmd("landmark genou 1 2 3", device="Gerät"), _cmd("dance \x07\x1b[2J"),
             _cmd("x" * 30_000), point, _cmd("status")]
    p.send(b"".join(batch))  # one write: the server handles them as one batch
    r = p.wait(len(batch) - 1)
    texts = [t for _, t in r]
    assert texts[0] == "error collect: unknown region 'caf\\xe9'; regions are " + \
        ", ".join(igtl.REGIONS)
    assert "unexpected TRANSFORM device '\\xe9'" in texts[1]
    assert "unknown region 'g\\xe9'" in texts[2]
    assert "unknown landmark 'genou'" in texts[3]
    assert "unknown command 'dance'" in texts[4]
    assert f"unknown command '{'x' * 80}...'; commands are collect" in texts[5]
    assert texts[6].startswith("ok status") and "anterior 1" in texts[6]
    assert all(t.isascii() and t.isprintable() for t in texts)
    assert [d for d, _ in r] == ["KneenavError"] * 6 + ["KneenavStatus"]
    p.close()


def test_safe_text_is_printable_ascii():
    assert safe_text("café\x00\x1b") == "caf\\xe9\\x00\\x1b"
    assert safe_text("a\nb") == "a\nb"
    assert safe_text("😀" * 10, limit=3) == "\\U0001f600" * 3 + "... (10 characters)"
    m = igtl_transport._string("ü" * 70_000, igtl.ERROR)
    assert len(m.pack()) < 65_000


def test_malformed_truncated_oversized_wrong_crc_unknown_type(server):
    p = _Peer(server.port)
    bad = [
        _raw("TRANSFORM", "StylusTipToReference", b"\0" * 10),  # short body
        _raw("POINT", "Stylus", b"\0" * 135),  # not a whole point
        _raw("STRING", "Cmd", struct.pack("> H H", 3, 50) + b"status"),  # length > body
        _raw("STRING", "Cmd", _string_body("état", encoding=3)),  # 'ASCII' but not
        _raw("STRING", "Cmd", _string_body("status", encoding=7)),  # unknown charset
        _raw("STRING", "Cmd", b"\xff" * 40, version=2),  # garbage extended header
        _raw("STRING", "Cmd", _string_body("status"), crc=12345),  # wrong CRC
        _raw("IMAGE", "Scan", b"\x01" * 100_000),  # unsupported: body skipped
        _raw("FOOBAR", "Dev", b"xyz"),
        _raw(b"\xff\xfe\xfd", "Dev", b""),
        _raw("", "", b""),
    ]
    p.send(b"".join(bad))
    r = [t for _, t in p.wait(len(bad))]
    assert all(t.startswith("error receive: ") for t in r), r
    assert all("malformed" in t for t in r[:6]), r
    assert "48 bytes, this one 10" in r[0] and "136-byte points, this one 135" in r[1]
    assert "says 50 bytes of text but carries 6" in r[2] and "encoding 7" in r[4]
    assert "unsupported text encoding" in r[5]
    assert "CRC" in r[6]
    assert all("unsupported message type" in t for t in r[7:])
    assert "'\\ufffd\\ufffd\\ufffd'" in r[9]
    assert "ok status" in p.status()  # the same connection is still in sync
    # truncated and stalled: the connection is closed after body_timeout_s
    q = _Peer(server.port)
    q.send(_cmd("status")[:63])
    assert q.closed.wait(5)
    assert "stalled for 0.5 s part-way; closing" in q.replies[0][1]
    # oversized: refused, the connection closed (it cannot resync)
    q = _Peer(server.port)
    q.send(_raw("POINT", "Stylus", b"", size=2**40))
    assert q.closed.wait(5)
    assert "claims a 1099511627776-byte body" in q.replies[0][1]
    assert "ok status" in p.status()
    p.close()


def test_random_bytes_abrupt_disconnects_and_many_clients(server):
    rng = np.random.default_rng(0)
    for k in range(60):  # random bytes, sometimes after a valid header, then a hard close
        with socket.create_connection(("127.0.0.1", server.port)) as s:
            blob = rng.bytes(int(rng.integers(1, 400)))
            if k % 3 == 0:
                blob = _raw(["STRING", "POINT", "TRANSFORM"][k % 9 // 3], "Dev", blob)
            if k % 4 == 0:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            s.sendall(blob)  # closed at once (RST with SO_LINGER 0)
    assert "ok status" in _answers_status(server)
    for k in range(30):  # disconnect half-way through a header, a body, or a reply
        with socket.create_connection(("127.0.0.1", server.port)) as s:
            s.sendall([_cmd("status")[:20], _cmd("status")[:65], _cmd("status") * 50][k % 3])
    assert "ok status" in _answers_status(server)
    # many clients: up to MAX_CLIENTS are served together, the next one is refused (once the
    # server has noticed that the abrupt clients above are gone: slow on a loaded machine)
    t0 = time.monotonic()
    while len(server._srv._conns) and time.monotonic() - t0 < 30:
        time.sleep(0.05)
    peers = [_Peer(server.port) for _ in range(igtl_transport.MAX_CLIENTS)]
    assert all("ok status" in p.status() for p in peers)
    extra = _Peer(server.port)
    assert extra.closed.wait(5)
    assert "already serves 16 clients" in extra.replies[0][1]
    for p in peers:
        p.close()
    t0 = time.monotonic()
    while len(server._srv._conns) and time.monotonic() - t0 < 5:
        time.sleep(0.05)
    assert "ok status" in _answers_status(server)  # the slots are free again


def test_random_bodies_with_valid_headers_and_crcs(server):
    """Random content that passes the framing checks reaches pyigtl and the protocol."""
    rng = np.random.default_rng(1)
    p = _Peer(server.port)
    data = []
    for k in range(600):
        kind = k % 3
        if kind == 0:
            mtype, body = "TRANSFORM", rng.bytes(48)
        elif kind == 1:
            mtype, body = "POINT", rng.bytes(136 * int(rng.integers(1, 4)))
        else:
            text = rng.bytes(int(rng.integers(0, 60)))
            enc = int(rng.choice([3, 106]))
            mtype, body = "STRING", struct.pack("> H H", enc, len(text)) + text
        data.append(_raw(mtype, rng.bytes(20), body))
    p.send(b"".join(data))
    status = p.status(timeout=30)  # after every one of them, on the same connection
    assert not p.closed.is_set()
    texts = [t for _, t in p.replies if t is not None]
    assert all(t.isascii() for t in texts)
    assert sum(t.startswith("error") for t in texts) >= 300, len(texts)
    assert status.startswith("ok status")
    assert "ok status" in _answers_status(server)
    p.close()


def test_memory_is_bounded_for_any_number_of_device_names(server):
    """Each distinct device name used to keep its last message (an IMAGE: its pixels)."""
    p = _Peer(server.port)
    image = pyigtl.ImageMessage(np.ones((1, 50, 100), dtype=np.uint8)).pack()[58:]

    def burst(first: int, n: int) -> None:
        data, target = [], len(p.replies) + 2 * n
        for i in range(first, first + n):
            data.append(_raw("IMAGE", f"Scan{i:07d}", image))
            data.append(_raw("TRANSFORM", f"Tool{i:07d}",
                             struct.pack("> 12f", *np.eye(4)[:3].T.ravel())))
        p.send(b"".join(data))
        p.wait(target, timeout=30)

    burst(0, 100)  # warm-up
    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        burst(100, 500)  # 1,000 new device names, 2.5 MB of images
        p.replies.clear()
        gc.collect()
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    assert grown < 500_000, grown
    assert "ok status" in p.status()
    p.close()


def test_inbox_of_a_client_keeps_only_recent_devices():
    import queue

    box = igtl_transport._Inbox(queue.Queue(), max_devices=3)
    for i in range(10):
        box[f"d{i}"] = i
    box["d8"] = 99
    assert list(box) == ["d7", "d9", "d8"] and box.queue.qsize() == 11


def test_server_binds_localhost_by_default(server):
    assert server.host == "127.0.0.1" and server._srv.server_address[0] == "127.0.0.1"
    import argparse

    from kneenav.cli import serve

    sub = argparse.ArgumentParser().add_subparsers()
    serve.add_parser(sub)
    args = sub.choices["serve"].parse_args([])
    assert args.host == "127.0.0.1"


def test_pivot_recording_is_bounded(monkeypatch):
    monkeypatch.setattr(igtl, "MAX_PIVOT_POSES", 30)
    srv = NavigationServer(NavigationSession(sim.demo_atlas(), "right"))
    rng = np.random.default_rng(4)
    poses = sim.circumduction_poses(np.array([10.0, -40.0, 430.0]), 40, 25.0, 0.3, rng)
    srv.handle(pyigtl.StringMessage("pivot start", device_name="Cmd"))
    out = [m for P in poses for m in srv.handle(pyigtl.TransformMessage(P, device_name=igtl
                                                                        .FEMUR_MARKER))]
    assert [m.string for m in out] == ["error pivot: recorded 30 poses, ignoring more: send "
                                       "'pivot stop'"]
    r = srv.handle(pyigtl.StringMessage("pivot stop", device_name="Cmd"))
    assert "from 30 poses" in r[-1].string
