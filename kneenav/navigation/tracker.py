"""OpenIGTLink *client* for a tracker server such as PlusServer.

PLUS streams tool poses as TRANSFORMs named in its ``FromToTo`` convention. The link takes the
stylus tip (``StylusTipToReference``: the tip in the femur reference frame; or the stylus
marker's pose ``StylusToReference`` for the server's own stylus calibration) and the femur
marker (``ReferenceToTracker``: reference -> camera, for pivoting), names configurable,
and feeds them to a :class:`~kneenav.navigation.igtl.NavigationServer` under the server's own
names, as if a client had sent them; Slicer keeps talking to the server on its own port.

When PLUS drops or is not up yet, the link reconnects with exponential back-off; every
message received whole before a drop has been handed to the server, whose state (the
``collect`` region, the session) does not depend on the link: collection resumes when PLUS
comes back. Each message's CRC is checked (a failed one is dropped and counted); other
message types and device names are skipped unread; a TRANSFORM whose header-v2 metadata
(as PLUS sends it) says ``TransformStatus`` is not ``OK`` or ``TransformValid`` is false
(tool out of view), or that holds NaN/inf, is ignored.
Link state changes are logged, one line each.
"""

from __future__ import annotations

import ipaddress
import logging
import re
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np
import pyigtl
from pyigtl.messages import CRC64, MessageBase

from ..errors import KneenavError
from .igtl import FEMUR_MARKER, STYLUS, STYLUS_MARKER
from .igtl_wire import parse_header

__all__ = ["TrackerClient", "TrackerStatus", "parse_address", "is_this_machine",
           "check_device_name", "device_map", "STYLUS_MARKER"]

#: a TRANSFORM body (header v2 metadata included) larger than this is skipped unread
MAX_TRANSFORM_BODY = 2**16
#: distinct ignored device names a link reports (once each) before it stops reporting
MAX_REPORTED_NAMES = 64
_TYPE_NAME = re.compile(rb"[A-Z0-9_]{1,12}")  # TRANSFORM, STT_TDATA, RTS_POLYDATA, ...
_logger = logging.getLogger(__name__)


def parse_address(text: str, what: str = "--tracker") -> tuple[str, int]:
    """``HOST:PORT`` (or ``PORT`` for localhost) as ``(host, port)``."""
    text = str(text).strip()
    host, sep, port = text.rpartition(":")
    host = host.strip("[]") if sep else "127.0.0.1"
    try:
        p = int(port)
    except ValueError:
        p = -1
    if not host or not 1 <= p <= 65535:
        raise KneenavError(f"{what} must be HOST:PORT with a port 1-65535 (e.g. localhost:18945, "
                           f"where PlusServer listens), got {text!r}")
    return host, p


def is_this_machine(host: str, served_host: str = "127.0.0.1") -> bool | None:
    """Whether ``host`` resolves to this machine: a loopback or unspecified address, an
    address of one of its interfaces (one a socket can bind), or an address of
    ``served_host`` (the interface the server listens on). None when ``host`` does not
    resolve now (a DNS name PlusServer's machine may get later: not refused)."""
    addrs = _addresses(host)
    if addrs is None:
        return None
    served = _addresses(served_host) or set()
    return any(a.is_loopback or a.is_unspecified or a in served or _bindable(a) for a in addrs)


def _addresses(host: str) -> set | None:
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except (OSError, UnicodeError):  # socket.gaierror is an OSError
        return None
    out = set()
    for info in infos:
        try:
            out.add(ipaddress.ip_address(str(info[4][0]).split("%")[0]))
        except ValueError:
            continue
    return out


def _bindable(addr) -> bool:
    """Whether a socket can bind ``addr``: it is one of this machine's addresses."""
    family = socket.AF_INET6 if addr.version == 6 else socket.AF_INET
    try:
        with socket.socket(family, socket.SOCK_DGRAM) as s:
            s.bind((str(addr), 0))
    except OSError:
        return False
    return True


def check_device_name(name: str, what: str) -> str:
    """An OpenIGTLink device name: 1-20 ASCII characters."""
    if not isinstance(name, str) or not name or not name.isascii() or len(name) > 20 \
            or not name.isprintable():
        raise KneenavError(f"{what} must be a device name of 1-20 printable ASCII characters "
                           f"(PLUS's FromToTo name, e.g. {STYLUS}), got {name!r}")
    return name


def device_map(stylus_device: str | None = None, reference_device: str = FEMUR_MARKER,
               stylus_marker_device: str | None = None) -> dict[str, str]:
    """PLUS's transform names -> the server's: the stylus as a calibrated tip
    (``stylus_device``, default :data:`STYLUS`) or as its marker (``stylus_marker_device``,
    fed as :data:`STYLUS_MARKER` for the server to calibrate), never both (each touch would
    count twice), and the femur reference marker."""
    if stylus_device is not None and stylus_marker_device is not None:
        raise KneenavError("give --stylus-device (a calibrated tip) or --stylus-marker-device "
                           "(kneenav calibrates it), not both")
    if stylus_marker_device is None:
        stylus = check_device_name(stylus_device or STYLUS, "--stylus-device"), STYLUS
    else:
        stylus = (check_device_name(stylus_marker_device, "--stylus-marker-device"),
                  STYLUS_MARKER)
    reference_device = check_device_name(reference_device, "--reference-device")
    if stylus[0] == reference_device:
        raise KneenavError(f"the stylus and --reference-device are both {reference_device!r}: "
                           "name the two PLUS transforms")
    return {stylus[0]: stylus[1], reference_device: FEMUR_MARKER}


@dataclass(frozen=True)
class TrackerStatus:
    """What the tracker link is doing: ``state`` is ``connecting`` (first try), ``connected``
    or ``waiting`` (lost or unreachable, retrying after ``retry_s``); ``last_error`` is why
    the last connection failed or ended (kept after reconnecting); counts are totals."""

    address: str
    state: str
    connections: int
    drops: int
    transforms: int
    ignored: int
    rejected: int
    last_error: str | None
    retry_s: float

    def summary(self) -> str:
        s = f"tracker {self.address} {self.state}"
        if self.state == "waiting":
            s += f" (retry in <= {self.retry_s:g} s: {self.last_error})"
        s += f"; {self.transforms} transforms used, {self.connections} connections"
        if self.drops:
            s += f", {self.drops} drops"
        if self.rejected:
            s += f", {self.rejected} messages rejected"
        return s


class _Lost(Exception):
    pass


class TrackerClient:
    """Connect to a tracker's OpenIGTLink server and feed its stylus and femur-marker
    TRANSFORMs into ``server`` (anything with ``feed(message)``, e.g. a NavigationServer);
    the device names as :func:`device_map` takes them."""

    def __init__(self, server, host: str, port: int, *, stylus_device: str | None = None,
                 reference_device: str = FEMUR_MARKER, stylus_marker_device: str | None = None,
                 min_backoff_s: float = 0.1, max_backoff_s: float = 5.0,
                 connect_timeout_s: float = 2.0, body_timeout_s: float = 5.0,
                 log=None) -> None:
        if not callable(getattr(server, "feed", None)):
            raise KneenavError(f"the tracker link feeds a NavigationServer, got "
                               f"{type(server).__name__}")
        names = device_map(stylus_device, reference_device, stylus_marker_device)
        if not 0 < min_backoff_s <= max_backoff_s:
            raise KneenavError("back-off must satisfy 0 < min_backoff_s <= max_backoff_s")
        self.server = server
        self.host, self.port = str(host), int(port)
        self.names = names
        self.min_backoff_s, self.max_backoff_s = float(min_backoff_s), float(max_backoff_s)
        self.connect_timeout_s, self.body_timeout_s = connect_timeout_s, body_timeout_s
        self.log = log
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._reported: set = set()
        self._st = dict(state="connecting", connections=0, drops=0, transforms=0, ignored=0,
                        rejected=0, last_error=None, retry_s=0.0)

    # ------------------------------------------------------------------ public
    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    def status(self) -> TrackerStatus:
        with self._cond:
            return TrackerStatus(address=self.address, **self._st)

    def wait_for(self, predicate, timeout: float = 10.0) -> bool:
        """Wait until ``predicate(status)`` holds (True) or ``timeout`` s pass (False)."""
        with self._cond:
            return self._cond.wait_for(
                lambda: predicate(TrackerStatus(address=self.address, **self._st)), timeout)

    def start(self) -> TrackerClient:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="kneenav-tracker", daemon=True)
        self._thread.start()
        sources = getattr(self.server, "status_sources", None)
        if isinstance(sources, list) and self._summary not in sources:
            sources.append(self._summary)  # Slicer's ``status`` reply names the link's state
        return self

    def _summary(self) -> str:
        return self.status().summary()

    def stop(self) -> None:
        self._stop.set()
        sources = getattr(self.server, "status_sources", None)
        if isinstance(sources, list) and self._summary in sources:
            sources.remove(self._summary)
        sock = self._sock
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(timeout=5)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # ------------------------------------------------------------------ internals
    def _say(self, text: str) -> None:
        if self.log:
            self.log(f"tracker: {text}")
        else:
            _logger.info("kneenav tracker: %s", text)

    def _count(self, key: str) -> None:
        with self._cond:
            self._st[key] += 1
            self._cond.notify_all()

    def _run(self) -> None:
        delay = self.min_backoff_s
        quiet = False  # an unreachable tracker is logged once until the state changes
        while not self._stop.is_set():
            try:
                sock = socket.create_connection((self.host, self.port), self.connect_timeout_s)
            except OSError as exc:
                why = exc.strerror or type(exc).__name__
                if not quiet:
                    self._say(f"cannot reach {self.address} ({why}); retrying with back-off up "
                              f"to {self.max_backoff_s:g} s")
                    quiet = True
                with self._cond:
                    self._st.update(state="waiting", last_error=why, retry_s=delay)
                    self._cond.notify_all()
                self._stop.wait(delay)
                delay = min(2 * delay, self.max_backoff_s)
                continue
            quiet = False
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
            sock.settimeout(0.2)
            self._sock = sock
            with self._cond:
                n = self._st["connections"] = self._st["connections"] + 1
                self._st["state"] = "connected"  # last_error: the last one, kept
                self._cond.notify_all()
            self._say(f"connected to {self.address} (connection {n}); taking "
                      + " and ".join(repr(k) if k == v else f"{k!r} as {v!r}"
                                     for k, v in self.names.items()))
            used = 0
            try:
                while not self._stop.is_set():
                    if self._receive(sock):
                        used += 1
                        delay = self.min_backoff_s  # a working link resets the back-off
                why = "stopped"
            except _Lost as exc:
                why = str(exc)
            except Exception as exc:  # never let the link die silently
                _logger.exception("kneenav tracker: link failed")
                why = f"internal error {type(exc).__name__}: {exc}"
            finally:
                self._sock = None
                sock.close()
            if self._stop.is_set():
                break
            with self._cond:
                self._st["drops"] += 1
                self._st.update(state="waiting", last_error=why, retry_s=delay)
                self._cond.notify_all()
            self._say(f"lost {self.address} ({why}) after {used} transforms on this connection; "
                      f"reconnecting in {delay:g} s; collection resumes when it is back")
            self._stop.wait(delay)
            delay = min(2 * delay, self.max_backoff_s)

    def _read(self, sock: socket.socket, n: int, idle_ok: bool) -> bytes | None:
        buf, last = b"", time.monotonic()
        while len(buf) < n:
            if self._stop.is_set():
                raise _Lost("stopped")
            try:
                chunk = sock.recv(min(n - len(buf), 2**16))
            except TimeoutError:
                if idle_ok and not buf:
                    return None
                if time.monotonic() - last > self.body_timeout_s:
                    raise _Lost(f"a message stalled for {self.body_timeout_s:g} s") from None
                continue
            except OSError as exc:
                raise _Lost(exc.strerror or type(exc).__name__) from None
            if not chunk:
                raise _Lost("the tracker closed the connection")
            buf += chunk
            last = time.monotonic()
        return buf

    def _skip(self, sock: socket.socket, n: int) -> None:
        while n:
            n -= len(self._read(sock, min(n, 2**16), False))

    def _report(self, key, text: str) -> None:
        if key not in self._reported and len(self._reported) < MAX_REPORTED_NAMES:
            self._reported.add(key)
            self._say(text)

    def _receive(self, sock: socket.socket) -> bool:
        """Read one message; True when it was fed to the server."""
        header = self._read(sock, MessageBase.IGTL_HEADER_SIZE, True)
        if header is None:
            return False
        h = parse_header(header)
        if h.version not in (1, 2, 3) or not _TYPE_NAME.fullmatch(h.raw_type.rstrip(b" \0")):
            raise _Lost("what arrived is not OpenIGTLink (is --tracker PlusServer's port?)")
        mtype, dev, size, crc = h.message_type, h.device_name, h.body_size, h.crc
        target = self.names.get(dev) if mtype == "TRANSFORM" else None
        if target is None or size > MAX_TRANSFORM_BODY:
            self._skip(sock, size)
            self._count("ignored")
            self._report((mtype, dev), f"ignoring {mtype} {dev!r} (kneenav takes the TRANSFORMs "
                         + " and ".join(repr(k) for k in self.names) + ")")
            return False
        body = self._read(sock, size, False) if size else b""
        if CRC64(body) != crc:
            self._count("rejected")
            self._report(("crc", dev), f"TRANSFORM {dev!r} failed its CRC check; dropped "
                         "(reported once)")
            return False
        msg = pyigtl.TransformMessage()
        try:
            msg.unpack(h.fields(), body)
            M = np.asarray(msg.matrix, dtype=float)
        except Exception as exc:  # struct.error, UnicodeDecodeError, ... from a bad body
            self._count("rejected")
            self._report(("bad", dev), f"malformed TRANSFORM {dev!r} ({exc}); dropped")
            return False
        meta = msg.metadata or {}
        status = str(meta.get("TransformStatus", "OK")).strip().upper()
        valid = str(meta.get("TransformValid", "true")).strip().lower() not in ("0", "false")
        why = (f"TransformStatus {status}" if status != "OK" else
               "TransformValid false" if not valid else
               None if M.shape == (4, 4) and np.isfinite(M).all() else "NaN/inf")
        if why is not None:
            self._count("ignored")
            self._report(("invalid", dev), f"ignoring {dev!r} while it is invalid ({why}): is "
                         "the tool in view? (reported once)")
            return False
        msg.device_name = target
        self.server.feed(msg)
        self._count("transforms")
        return True
