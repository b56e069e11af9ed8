"""OpenIGTLink on the wire, as the navigation server receives it: the 58-byte header,
buffered reads from a client socket, and a tracker's stream of version-1 TRANSFORMs taken
many at a time (a burst of 1,000 stylus tips is parsed in one pass over the buffer instead
of message by message: it sits between the last point and the registration)."""

from __future__ import annotations

import socket
import struct
import time
from typing import NamedTuple

import numpy as np
from pyigtl.messages import CRC64, MessageBase

#: most bytes one recv() of a client connection takes
READ_CHUNK = 2**16
_HEADER = struct.Struct("> H 12s 20s II Q Q")


class Header(NamedTuple):
    """An OpenIGTLink message header, its text fields decoded and stripped."""

    version: int
    raw_type: bytes
    message_type: str
    device_name: str
    timestamp: float
    body_size: int
    crc: int

    def fields(self) -> dict:
        """The header as pyigtl's ``MessageBase.unpack`` takes it."""
        return {"header_version": self.version, "message_type": self.message_type,
                "device_name": self.device_name, "timestamp": self.timestamp,
                "body_size": self.body_size}


def parse_header(header: bytes) -> Header:
    """Decode the 58-byte header (big-endian; timestamp as seconds + 2^-32 fractions)."""
    version, mtype, dev, ts1, ts2, size, crc = _HEADER.unpack(header)
    strip = _STRIP
    return Header(version, mtype, mtype.decode("utf-8", "replace").rstrip(strip),
                  dev.decode("utf-8", "replace").rstrip(strip), ts1 + ts2 / 2.0**32, size, crc)


_TRANSFORM_BODY = struct.Struct("> 12f")
_BODY_SIZE = struct.Struct("> Q")
#: a version-1 TRANSFORM as the tracker streams it: header and its 48-byte body
_TRANSFORM_WIRE = np.dtype([("version", ">u2"), ("type", "S12"), ("device", "S20"),
                            ("ts1", ">u4"), ("ts2", ">u4"), ("size", ">u8"), ("crc", ">u8"),
                            ("body", "V48")])
_STRIP = " \t\r\n\0"
#: fewest whole TRANSFORMs in the buffer worth parsing at once
MIN_RUN = 8
#: how a version-1 TRANSFORM's header begins (version, type)
_RUN_HEAD = struct.pack("> H 12s", 1, b"TRANSFORM")


class _Closed(Exception):
    pass


class _Stalled(_Closed):
    pass


class _Reader:
    """Buffered reads from one client socket: a recv() takes whatever has arrived (up to
    :data:`READ_CHUNK` bytes), so a burst of small messages costs a few system calls
    instead of two per message."""

    def __init__(self, sock: socket.socket, stop, timeout_s: float = 5.0):
        self.sock, self.stop, self.timeout_s = sock, stop, timeout_s
        self.buf = bytearray()
        self.pos = 0

    def has_message(self) -> bool:
        """Whether a whole message (header and body) is already buffered."""
        avail = len(self.buf) - self.pos
        if avail < MessageBase.IGTL_HEADER_SIZE:
            return False
        return avail >= MessageBase.IGTL_HEADER_SIZE + _BODY_SIZE.unpack_from(
            self.buf, self.pos + 42)[0]

    def read(self, n: int, idle_ok: bool = False) -> bytes:
        """Exactly ``n`` bytes. TimeoutError when ``idle_ok`` and nothing is pending;
        _Stalled when a message stops part-way; _Closed when the connection ends."""
        last = time.monotonic()
        while len(self.buf) - self.pos < n:
            if self.stop():
                raise _Closed
            try:
                chunk = self.sock.recv(max(READ_CHUNK, n - len(self.buf) + self.pos))
            except TimeoutError:
                if idle_ok and len(self.buf) == self.pos:
                    raise
                if time.monotonic() - last > self.timeout_s:
                    raise _Stalled from None
                continue
            except OSError:
                raise _Closed from None
            if not chunk:
                raise _Closed
            if self.pos:
                del self.buf[:self.pos]
                self.pos = 0
            self.buf += chunk
            last = time.monotonic()
        out = bytes(self.buf[self.pos:self.pos + n])
        self.pos += n
        if self.pos == len(self.buf):  # all consumed: hold no memory while idle
            self.buf, self.pos = bytearray(), 0
        return out

    def take_transforms(self, out: list, limit: int) -> int:
        """Append to ``out`` up to ``limit`` whole version-1 48-byte TRANSFORMs from the head
        of the buffer, as ``(device, timestamp, body)``: what :meth:`read` and
        :func:`parse_header` give one by one, parsed in one pass. Stops before the first
        other message, the first whose CRC fails and the first not whole yet (all left to
        the one-by-one path, which answers them). Returns how many it took (0 below
        :data:`MIN_RUN`: a tracker streaming at its rate sends one at a time)."""
        size = _TRANSFORM_WIRE.itemsize
        k = min(limit, (len(self.buf) - self.pos) // size)
        if k < MIN_RUN or not all(self.buf.startswith(_RUN_HEAD, self.pos + i * size)
                                  for i in (0, MIN_RUN - 1)):
            return 0  # a cheap look first: other messages come one by one
        raw = bytes(self.buf[self.pos:self.pos + k * size])  # a copy: buf must stay resizable
        m = np.frombuffer(raw, _TRANSFORM_WIRE)
        ok = (m["version"] == 1) & (m["type"] == b"TRANSFORM") & (m["size"] == 48)
        k = k if ok.all() else int(np.argmin(ok))
        bodies = [raw[o:o + 48] for o in range(58, k * size, size)]
        bad = [CRC64(b) != c for b, c in zip(bodies, m["crc"][:k].tolist(), strict=True)]
        if any(bad):
            k = bad.index(True)
        if k == 0:
            return 0
        devices = m["device"][:k].tolist()  # bytes, trailing NULs dropped
        names = {d: d.decode("utf-8", "replace").rstrip(_STRIP) for d in set(devices)}
        stamps = (m["ts1"][:k] + m["ts2"][:k] / 2.0**32).tolist()  # as parse_header's sum
        out.extend(zip([names[d] for d in devices], stamps, bodies[:k], strict=True))
        self.pos += k * size
        if self.pos == len(self.buf):
            self.buf, self.pos = bytearray(), 0
        return k


class TransformBatch(list):
    """Consecutive version-1 TRANSFORMs of one connection, ``(device, timestamp, body)``
    each, handed to the worker as one queue item (one lock and one wake-up, not one each)."""


class ReceivedTransform:
    """A version-1 TRANSFORM decoded without pyigtl's per-message overhead (a tracker
    streams hundreds a second); it has the fields the server reads from a pyigtl message."""

    __slots__ = ("device_name", "timestamp", "matrix")
    message_type = "TRANSFORM"
    header_version = 1

    def __init__(self, device_name: str, timestamp: float, body: bytes):
        v = _TRANSFORM_BODY.unpack(body)  # R11 R21 R31 R12 R22 R32 R13 R23 R33 TX TY TZ
        self.device_name, self.timestamp = device_name, timestamp
        self.matrix = np.array([[v[0], v[3], v[6], v[9]], [v[1], v[4], v[7], v[10]],
                                [v[2], v[5], v[8], v[11]], [0.0, 0.0, 0.0, 1.0]])
