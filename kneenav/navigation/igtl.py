"""OpenIGTLink server: a tracker (or PLUS) streams stylus and femur-marker poses, 3D Slicer
sends commands and shows the registration and the resection plane.

Wire protocol (device names; all coordinates in the femur reference frame, mm):

Received
  TRANSFORM ``StylusTipToReference``  translation = stylus tip. Added to the current region
            while collecting; otherwise kept as the tip for ``landmark`` / ``verify``.
  TRANSFORM ``StylusToReference``     stylus marker pose: recorded by ``stylus-pivot``; once
            calibrated each pose gives the tip (pose @ tip offset), as StylusTipToReference.
  TRANSFORM ``ReferenceToTracker``    femur marker -> camera pose; recorded while pivoting.
  POINT     (any device)              each point goes to the region named by its group
            field, else to the current ``collect`` region; group ``landmark``: the point's
            name is a landmark name.
  STRING    (any device)              commands: ``collect <region>``, ``collect stop``,
            ``landmark <name> [x y z]``, ``pivot start|stop``, ``stylus-pivot start|stop``,
            ``register``,
            ``quality``, ``verify``, ``status``, ``reset``, ``save``.
Sent (after an accepted registration, in this order; see the README's device table)
  TRANSFORM ``AtlasToReference``      atlas -> reference (inverse of the registration)
  TRANSFORM ``ResectionToReference``  plane frame: origin on the plane, z = normal
  POLYDATA  ``AtlasModel``            the atlas surface in the reference frame
  POLYDATA  ``DigitizedPoints``       the points (vertex cells), point scalars
                                      ``residual_mm``: signed distance from the atlas
  POLYDATA  ``ResectionPlane``        an 80 mm square on the distal resection plane
  POLYDATA  ``MechanicalAxis``        line knee centre -> hip centre
  POLYDATA  ``APAxis``                line through the knee centre along the AP axis
  POINT     ``HipCenter``                   kinematic hip centre after ``pivot stop``
  STRING    ``KneenavStatus``               ``ok <command>: <details>``
  STRING    ``KneenavQuality``              quality report as JSON
  STRING    ``KneenavError``                ``error <what>: <message>``; the server keeps running,
                                            also after an internal error (traceback in its log)

``register`` sends the TRANSFORMs and POLYDATA only when the registration is accepted (the
registration first, at once: after the points are on disk, before its own journal record
is, and after the replies to the commands before it); a rejected one sends
``KneenavQuality`` and a ``KneenavError`` with the reasons, and nothing else.

Every STRING the server sends is plain ASCII (other characters as ``\\xe9``-style escapes,
long echoes shortened): pyigtl cannot encode non-ASCII text, and a reply that cannot be packed
would be lost together with the rest of its batch. The server keeps no per-device state
(any number of device names costs no memory), takes at most :data:`MAX_CLIENTS` connections
and :data:`MAX_QUEUED` unprocessed messages (then reading a socket waits: TCP backpressure).

pyigtl keeps only the latest message per device name; :func:`attach_inbox` gives a client a
queue that keeps every message, in order (and remembers the latest message of at most
:data:`MAX_DEVICES` device names).
"""

from __future__ import annotations

import json
import logging
import queue
import socket
import socketserver
import struct
import threading
import time
import traceback
from collections import OrderedDict

import numpy as np
import pyigtl
from pyigtl.comm import OpenIGTLinkBase
from pyigtl.messages import CRC64, MessageBase

from ..errors import KneenavError
from .display import Scene, session_scene
from .igtl_wire import (
    ReceivedTransform,
    TransformBatch,
    _Closed,
    _Reader,
    _Stalled,
    parse_header,
)
from .polydata import PolyDataMessage, cells, triangles
from .session import REGIONS, NavigationSession
from .stylus import StylusCalibration, calibrate_stylus

__all__ = [
    "NavigationServer",
    "attach_inbox",
    "DEFAULT_PORT",
    "STYLUS",
    "STYLUS_MARKER",
    "FEMUR_MARKER",
    "REGISTRATION",
    "RESECTION",
    "HIP_CENTER",
    "ATLAS_MODEL",
    "POINTS_MODEL",
    "PLANE_MODEL",
    "MECHANICAL_AXIS",
    "AP_AXIS",
    "SCENE_DEVICES",
    "scene_messages",
    "STATUS",
    "QUALITY",
    "ERROR",
    "COMMANDS",
]

DEFAULT_PORT = 18944
STYLUS = "StylusTipToReference"
#: the stylus marker's own pose (PLUS's StylusToReference): recorded by ``stylus-pivot``,
#: afterwards each pose gives a tip (pose @ [tip offset, 1]) exactly as a StylusTipToReference
STYLUS_MARKER = "StylusToReference"
FEMUR_MARKER = "ReferenceToTracker"
REGISTRATION = "AtlasToReference"
RESECTION = "ResectionToReference"
HIP_CENTER = "HipCenter"
ATLAS_MODEL = "AtlasModel"
POINTS_MODEL = "DigitizedPoints"
PLANE_MODEL = "ResectionPlane"
MECHANICAL_AXIS = "MechanicalAxis"
AP_AXIS = "APAxis"
#: what an accepted registration sends after AtlasToReference, in this order
SCENE_DEVICES = (RESECTION, ATLAS_MODEL, POINTS_MODEL, PLANE_MODEL, MECHANICAL_AXIS, AP_AXIS)
STATUS = "KneenavStatus"
#: (device names are at most 20 bytes on the wire)
QUALITY = "KneenavQuality"
ERROR = "KneenavError"
COMMANDS = ("collect", "landmark", "pivot", "stylus-pivot", "register", "quality", "verify",
            "status", "reset", "save")
#: a message body larger than this is refused and the connection closed (cannot resync)
MAX_BODY_BYTES = 16 * 2**20
#: message types the server unpacks; any other type's body is skipped unread
ACCEPTED_TYPES = ("TRANSFORM", "POINT", "STRING")
#: simultaneous client connections (tracker bridge, Slicer, ...); more are refused
MAX_CLIENTS = 16
#: received messages waiting for the worker; beyond this the receiving threads wait
MAX_QUEUED = 20_000
#: latest-message-per-device entries an :func:`attach_inbox` inbox remembers
MAX_DEVICES = 256
#: femur-marker poses one ``pivot start`` records at most (a pivoting needs a few hundred)
MAX_PIVOT_POSES = 20_000
#: longest text (characters) echoed back in a STRING reply
MAX_ECHO_CHARS = 4000
#: most TRANSFORMs handed to the worker as one queue item
TRANSFORM_BATCH = 64
#: longest a worker pass goes on taking messages that arrive while it runs (s) before it
#: commits and replies
PASS_S = 0.05
_logger = logging.getLogger(__name__)


def safe_text(text, limit: int = MAX_ECHO_CHARS) -> str:
    """``text`` as printable ASCII that pyigtl can always pack: non-ASCII characters and
    control characters become backslash escapes, and a long text is shortened."""
    text = str(text)
    if len(text) > limit:
        text = f"{text[:limit]}... ({len(text)} characters)"
    out = text.encode("ascii", "backslashreplace").decode("ascii")
    if any(c < " " and c not in "\n\t" for c in out):
        out = "".join(c if c >= " " or c in "\n\t" else f"\\x{ord(c):02x}" for c in out)
    return out


def _q(name, limit: int = 80) -> str:
    """A name echoed from the wire: quoted, shortened (escaped later by safe_text)."""
    name = str(name)
    return repr(name if len(name) <= limit else name[:limit] + "...")


def _string(text: str, device: str, limit: int = MAX_ECHO_CHARS) -> pyigtl.StringMessage:
    return pyigtl.StringMessage(safe_text(text, limit), device_name=device)


class _Inbox(OrderedDict):
    """pyigtl's per-device 'latest message' dict that also queues every message; it keeps
    the latest message of at most ``max_devices`` device names (least recent dropped)."""

    def __init__(self, q: queue.Queue, max_devices: int = MAX_DEVICES):
        super().__init__()
        self.queue = q
        self.max_devices = max_devices

    def __setitem__(self, key, value):
        super().__setitem__(key, value)
        self.move_to_end(key)
        while len(self) > self.max_devices:
            self.popitem(last=False)
        self.queue.put(value)


def attach_inbox(connection: OpenIGTLinkBase) -> queue.Queue:
    """Make a pyigtl client/server keep every incoming message in a queue (returned)."""
    q: queue.Queue = queue.Queue()
    with connection.lock_incoming_messages:
        connection.incoming_messages = _Inbox(q)
    return q


class _Connection:
    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.lock = threading.Lock()
        self.open = True
        #: replies still go to this client (False once one could not be sent whole)
        self.writable = True
        self.batch: list = []  # received TRANSFORM bodies not yet handed to the worker

    def send(self, data: bytes) -> None:
        """Send a reply; one that cannot be sent (the client takes no replies: its buffer
        stays full for the socket timeout, or it is gone) ends the replies to this client,
        not the reading of what it sends (a tracker bridge that only streams)."""
        with self.lock:
            if not self.open or not self.writable:
                return
            try:
                self.sock.sendall(data)
            except OSError as exc:  # part of a message may be out: the stream is broken
                self.writable = False
                _logger.warning("kneenav navigation server: a client takes no replies (%s); "
                                "none is sent to it any more, what it sends is still taken",
                                exc)


class _Handler(socketserver.BaseRequestHandler):
    def handle(self):  # one thread per client
        srv: _IGTLServer = self.server
        conn = _Connection(self.request)
        if not srv._add(conn):
            srv._error(conn, f"the server already serves {MAX_CLIENTS} clients; closing this "
                       "connection: close another client first")
            return
        stop = lambda: srv.communication_thread_stop_requested or not conn.open  # noqa: E731
        timeout = srv.body_timeout_s
        reader = _Reader(self.request, stop, timeout)
        try:
            self.request.settimeout(0.2)
            # replies are small and go out as they are ready: Nagle's algorithm held the
            # registration behind the unacknowledged replies before it (2-6 ms)
            self.request.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            while not stop():
                if reader.take_transforms(conn.batch, TRANSFORM_BATCH - len(conn.batch)):
                    if len(conn.batch) >= TRANSFORM_BATCH or not reader.has_message():
                        srv._queue_batch(conn)
                    continue
                try:
                    header = reader.read(MessageBase.IGTL_HEADER_SIZE, idle_ok=True)
                except TimeoutError:
                    continue
                srv._receive(conn, header, reader.read)
                if len(conn.batch) >= TRANSFORM_BATCH or not reader.has_message():
                    srv._queue_batch(conn)  # nothing more has arrived whole: hand it over
        except _Stalled:
            srv._error(conn, f"a message stalled for {timeout:g} s part-way; closing the "
                       "connection (it cannot resync): reconnect and resend")
        except _Closed:
            pass
        except Exception:  # never let one connection's failure pass silently
            _logger.exception("kneenav navigation server: connection handler failed")
        finally:
            srv._queue_batch(conn)  # what arrived whole before the end is kept
            srv._remove(conn)


class _IGTLServer(socketserver.ThreadingMixIn, pyigtl.OpenIGTLinkServer):
    """pyigtl's server, made safe for navigation: any thread may create it (no signal
    handlers), several clients at once (tracker bridge + Slicer), every message is kept in
    order, replies go straight to every client, disconnects are noticed, malformed or
    unsupported messages are answered with an error STRING instead of being dropped."""

    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 64
    #: a message whose body stalls this long (s) closes its connection (cannot resync)
    body_timeout_s = 5.0

    def __init__(self, host: str, port: int, inbox: queue.Queue):
        OpenIGTLinkBase.__init__(self)
        self.host = host
        socketserver.TCPServer.__init__(self, (host, port), _Handler)
        self.port = self.server_address[1]
        self.inbox = inbox
        self.incoming_messages = None  # no per-device state: every message goes to inbox
        self._conns: set[_Connection] = set()
        self._conns_lock = threading.Lock()
        self._thread: threading.Thread | None = None

    def start(self):
        self._started = True
        self._thread = threading.Thread(target=self.serve_forever, name="kneenav-igtl", daemon=True)
        self._thread.start()

    def stop(self):
        self.communication_thread_stop_requested = True
        self.shutdown()
        self.server_close()
        with self._conns_lock:
            for c in list(self._conns):
                c.open = False
                try:
                    c.sock.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def _add(self, conn) -> bool:
        with self._conns_lock:
            if len(self._conns) >= MAX_CLIENTS:
                return False
            self._conns.add(conn)
        self._connected = True
        return True

    def _remove(self, conn):
        conn.open = False
        with self._conns_lock:
            self._conns.discard(conn)
            self._connected = bool(self._conns)

    def send_message(self, message, wait=True):
        if not isinstance(message, MessageBase) or not message.is_valid:
            return False
        try:
            data = message.pack()
        except Exception:  # a reply that cannot be packed must not take its batch along
            _logger.exception("kneenav navigation server: cannot pack a %s reply",
                              message.message_type)
            data = _string(f"error server: a {message.message_type} reply to "
                           f"{message.device_name!r} could not be encoded and was dropped",
                           ERROR).pack()
        with self._conns_lock:
            conns = list(self._conns)
        for c in conns:
            c.send(data)
        return bool(conns)

    def _error(self, conn, text: str) -> None:
        conn.send(_string(f"error receive: {text}", ERROR).pack())

    def _queue_batch(self, conn) -> None:
        """Hand the connection's received TRANSFORMs to the worker as one item; while more
        than MAX_QUEUED messages' worth of batches wait, reading this socket waits."""
        if not conn.batch:
            return
        batch, conn.batch = TransformBatch(conn.batch), []
        while (self.inbox.qsize() >= MAX_QUEUED // TRANSFORM_BATCH
               and not self.communication_thread_stop_requested):
            time.sleep(0.001)
        self._queue(batch)

    def _queue(self, msg) -> None:
        while not self.communication_thread_stop_requested:
            try:
                self.inbox.put(msg, timeout=0.2)
                return
            except queue.Full:
                continue

    def _receive(self, conn, header: bytes, read) -> None:
        h = parse_header(header)
        version, mtype, dev = h.version, h.message_type, h.device_name
        size, crc = h.body_size, h.crc
        if size > MAX_BODY_BYTES:
            self._error(conn, f"{mtype} message from {_q(dev)} claims a {size}-byte body (limit "
                        f"{MAX_BODY_BYTES}); closing the connection: reconnect and resend")
            conn.open = False
            return
        if mtype not in ACCEPTED_TYPES:
            while size:  # skip the body in pieces, never holding it whole
                size -= len(read(min(size, 2**16)))
            self._error(conn, f"unsupported message type {_q(mtype)} from {_q(dev)}; kneenav takes "
                        "TRANSFORM, POINT and STRING")
            return
        body = read(size) if size else b""
        if CRC64(body) != crc:
            self._error(conn, f"{mtype} message from {_q(dev)} failed its CRC check; dropped")
            return
        if version == 1 and mtype == "TRANSFORM" and size == 48:  # the tracker's stream
            conn.batch.append((dev, h.timestamp, body))
            return
        self._queue_batch(conn)  # in order: the TRANSFORMs before this message first
        msg = MessageBase.create_message(mtype)
        fields = h.fields()
        why = _check_body(version, mtype, body)
        if why is None:
            try:
                msg.unpack(fields, body)
            except Exception as exc:  # struct.error, UnicodeDecodeError, ... from a bad body
                why = str(exc)
                if isinstance(exc, TypeError) and "BaseException" in why:  # pyigtl's raise("")
                    why = "unsupported text encoding in the body or its metadata"
        if why is not None:
            self._error(conn, f"malformed {mtype} message from {_q(dev)} ({why}); dropped")
            return
        self._queue(msg)


def _check_body(version: int, mtype: str, body: bytes) -> str | None:
    """Why a version-1 body does not have its type's layout (pyigtl would read a part)."""
    if version != 1:
        return None
    if mtype == "TRANSFORM" and len(body) != 48:
        return f"a TRANSFORM body is 48 bytes, this one {len(body)}"
    if mtype == "POINT" and (not body or len(body) % 136):
        return f"a POINT body is a whole number (> 0) of 136-byte points, this one {len(body)}"
    if mtype == "STRING":
        if len(body) < 4:
            return f"a STRING body has a 4-byte header, this one is {len(body)} bytes"
        encoding, n = struct.unpack("> H H", body[:4])
        if len(body) != 4 + n:
            return f"the STRING says {n} bytes of text but carries {len(body) - 4}"
        if encoding not in (3, 106):
            return (f"STRING text encoding {encoding} is not supported: send US-ASCII (3) "
                    "or UTF-8 (106)")
    return None


def _per_point(value, n: int, what: str) -> list:
    """A POINT field (names, groups): one string for all points, or one per point."""
    if not value:
        return [""] * n
    if isinstance(value, str):
        return [value] * n
    v = [str(x) for x in value]
    if len(v) != n:
        raise KneenavError(f"{what} lists {len(v)} items for {n} points; give one per point "
                           "or a single string; ignored")
    return v


def scene_messages(scene: Scene) -> list:
    """The messages that show an accepted registration in 3D Slicer (patient frame, mm):
    the resection plane's frame, the atlas surface, the digitized points with their
    residuals (point scalars ``residual_mm``), the resection plane and the two axes."""
    n = len(scene.points)
    line = cells([[0, 1]])
    return [
        pyigtl.TransformMessage(scene.resection_matrix, device_name=RESECTION),
        PolyDataMessage(scene.atlas_vertices, polygons=triangles(scene.atlas_faces),
                        device_name=ATLAS_MODEL),
        PolyDataMessage(scene.points, vertices=np.column_stack(
            [np.ones(n, np.uint32), np.arange(n, dtype=np.uint32)]).ravel(),
            attributes={"residual_mm": scene.residual_mm}, device_name=POINTS_MODEL),
        PolyDataMessage(scene.plane_corners, polygons=cells([[0, 1, 2, 3]]),
                        device_name=PLANE_MODEL),
        PolyDataMessage(scene.mechanical_axis, lines=line, device_name=MECHANICAL_AXIS),
        PolyDataMessage(scene.ap_axis, lines=line, device_name=AP_AXIS),
    ]


def _fmt(p) -> str:
    return "[" + ", ".join(f"{x:.2f}" for x in np.asarray(p).ravel()) + "]"


class NavigationServer:
    """Serve a :class:`NavigationSession` over OpenIGTLink (see the module doc for the protocol).

    ``port=0`` picks a free port (read ``.port``). Binds to localhost unless ``host`` says
    otherwise. ``start()`` returns at once (threads); ``serve_forever()`` blocks until
    ``stop()``. :meth:`handle` is the protocol itself, usable without sockets.
    """

    def __init__(self, session: NavigationSession, port: int = DEFAULT_PORT,
                 host: str = "127.0.0.1", log=None) -> None:
        if not isinstance(session, NavigationSession):
            raise KneenavError(f"expected a NavigationSession, got {type(session).__name__}")
        self.session = session
        self.host = host
        self.requested_port = int(port)
        self.log = log
        self.region: str | None = None
        self.pivoting = False
        self.poses: list[np.ndarray] = []
        self.tip: np.ndarray | None = None
        self.stylus: StylusCalibration | None = None  #: from the last ``stylus-pivot stop``
        self.stylus_pivoting = False
        self.stylus_poses: list[np.ndarray] = []
        self._told_uncalibrated = False
        self._pending: dict[str, list] = {}
        self._inbox: queue.Queue = queue.Queue(maxsize=MAX_QUEUED)
        self._srv: _IGTLServer | None = None
        self._worker: threading.Thread | None = None
        self._stop = threading.Event()
        self._send_now = None  # set while serving: replies that must not wait for the batch
        self._replies: list | None = None  # a worker pass's replies so far (see _send_first)
        self._current: list | None = None  # handle()'s replies before the current command
        self._registered = False  # a register ran in this worker pass
        #: callables whose text the ``status`` reply appends (the tracker link's state)
        self.status_sources: list = []

    # ------------------------------------------------------------------ lifecycle
    @property
    def port(self) -> int:
        return self._srv.port if self._srv is not None else self.requested_port

    def start(self) -> NavigationServer:
        try:
            self._srv = _IGTLServer(self.host, self.requested_port, self._inbox)
        except OSError as exc:
            raise KneenavError(
                f"cannot listen on {self.host}:{self.requested_port} ({exc.strerror}); is another "
                "server running? choose another --port"
            ) from None
        self._srv.start()
        self._send_now = self._srv.send_message
        self._stop.clear()
        self._worker = threading.Thread(target=self._loop, name="kneenav-nav", daemon=True)
        self._worker.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._worker is not None:
            self._worker.join(timeout=5)
        if self._srv is not None:
            self._srv.stop()

    def serve_forever(self) -> None:
        if self._srv is None:
            self.start()
        try:
            while not self._stop.wait(0.5):
                pass
        finally:
            self.stop()

    def feed(self, message) -> None:
        """Queue a message received elsewhere (a tracker link) as if a client had sent it;
        waits while the queue is full (backpressure), returns at once once stopped."""
        while not self._stop.is_set():
            try:
                self._inbox.put(message, timeout=0.2)
                return
            except queue.Full:
                continue

    def __enter__(self):
        return self.start() if self._srv is None else self

    def __exit__(self, *exc):
        self.stop()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self._pass()
            except Exception as exc:  # never let one bad pass end the server
                try:
                    self._srv.send_message(self._internal("server", exc))
                except Exception:
                    _logger.exception("kneenav navigation server: cannot send an error reply")

    def _queued(self) -> list:
        """Every message queued now (without waiting)."""
        out = []
        while True:
            try:
                out.append(self._inbox.get_nowait())
            except queue.Empty:
                return out

    def _pass(self) -> None:
        """One pass of the worker: handle every queued message, then what has arrived
        meanwhile (a burst still being read: one fsync for it, not one per pass), until
        nothing more is queued, :data:`PASS_S` has passed or a ``register`` ran (its scene
        and replies must not wait); then make it durable and send the replies."""
        try:
            batch = [self._inbox.get(timeout=0.05)]
        except queue.Empty:
            return
        self._registered = False
        replies: list = []
        self._replies = replies  # what _send_first sends ahead of an early reply
        end = time.monotonic() + PASS_S
        try:
            with self.session.batch():  # one durable commit for the batch, before any reply
                while batch:
                    for m in batch + self._queued():
                        if isinstance(m, TransformBatch):
                            replies += self._transforms(m)
                        else:
                            replies += self.handle(m, flush=False)
                    more = time.monotonic() < end and not self._registered
                    batch = self._queued() if more else []
                replies += self._flush()
        finally:
            self._replies = None
        for r in replies:
            self._srv.send_message(r)

    def _send_first(self, message) -> bool:
        """Inside a worker pass, send ``message`` at once, after the replies to the messages
        before it (this batch's earlier ones and the current message's so far): replies go
        out in the order of their commands. Only for a caller that has made every earlier
        change of the batch durable (register: ``commit_started`` before it). False outside
        a pass (nothing sent: the caller returns ``message`` with its other replies)."""
        if self._send_now is None or self._replies is None:
            return False
        for earlier in (self._replies, self._current):
            if earlier:
                for r in earlier:
                    self._send_now(r)
                earlier.clear()  # in place: the lists the pass and handle() go on with
        self._send_now(message)
        return True

    # ------------------------------------------------------------------ protocol
    def handle(self, message, flush: bool = True) -> list:
        """Process one received message; return the reply messages. Never raises: bad input
        becomes an error STRING, and so does an internal error (its traceback logged)."""
        out: list = []
        try:
            mtype = getattr(message, "message_type", "")
            dev = getattr(message, "device_name", "")
            if mtype == "TRANSFORM":
                out += self._on_transform(dev, message.matrix)
            elif mtype == "POINT":
                out += self._on_points(dev, message)
            elif mtype == "STRING":
                out += self._flush()
                self._current = out  # the replies that precede the command's own
                try:
                    out += self._on_command(str(message.string))
                finally:
                    self._current = None
            else:
                out.append(self._err("receive", f"unsupported message type {_q(mtype)}"))
            if flush:
                out += self._flush()
        except KneenavError as exc:
            out.append(self._err("receive", str(exc)))
        except Exception as exc:
            out.append(self._internal("receive", exc))
        return out

    def _transforms(self, items: TransformBatch) -> list:
        """The TRANSFORMs of one TransformBatch, as :meth:`handle` would take them one by
        one; a run of stylus tips while collecting is decoded at once."""
        out: list = []
        i, n = 0, len(items)
        while i < n:
            if items[i][0] == STYLUS and self.region is not None:
                j = i
                while j < n and items[j][0] == STYLUS:
                    j += 1
                try:
                    out += self._stylus_run(items[i:j])
                except Exception as exc:
                    out.append(self._internal("receive", exc))
                i = j
            else:
                out += self.handle(ReceivedTransform(*items[i]), flush=False)
                i += 1
        return out

    def _stylus_run(self, items) -> list:
        v = np.frombuffer(b"".join(b for _, _, b in items), dtype=">f4").reshape(-1, 12)
        v = v.astype(float)
        ok = np.isfinite(v).all(axis=1)
        out = [self._err("receive", f"TRANSFORM {STYLUS!r} contains NaN or inf; ignored")
               for _ in range(int(len(v) - ok.sum()))]
        tips = v[ok, 9:12]
        if len(tips):
            self.tip = tips[-1].copy()
            self._pending.setdefault(self.region, []).append(tips)
        return out

    def _internal(self, what: str, exc: BaseException):
        """Log an unexpected exception's traceback; the error STRING that answers it."""
        tb = "".join(traceback.format_exception(exc)).rstrip()
        if self.log:
            self.log(f"internal error in {what}:\n{tb}")
        else:
            _logger.error("kneenav navigation server: internal error in %s:\n%s", what, tb)
        return _string(
            f"error {what}: internal error {type(exc).__name__}: {exc}; the message was dropped "
            "and the server keeps running (traceback in the server log)",
            ERROR,
        )

    def _err(self, what: str, text: str):
        if self.log:
            self.log(f"error {what}: {text}")
        return _string(f"error {what}: {text}", ERROR)

    def _ok(self, what: str, text: str):
        if self.log:
            self.log(f"ok {what}: {text}")
        return _string(f"ok {what}: {text}", STATUS)

    def _on_transform(self, dev: str, matrix) -> list:
        try:
            M = np.asarray(matrix, dtype=float)
        except (TypeError, ValueError):
            M = None
        if M is None or M.shape != (4, 4):
            shape = "not a numeric array" if M is None else f"shape {M.shape}"
            return [self._err("receive", f"TRANSFORM {_q(dev)} must be a 4 x 4 matrix, got "
                              f"{shape}; ignored")]
        if not np.isfinite(M).all():
            return [self._err("receive", f"TRANSFORM {_q(dev)} contains NaN or inf; ignored")]
        if dev == STYLUS_MARKER:
            if self.stylus_pivoting:
                return self._record(self.stylus_poses, M, "stylus-pivot")
            if self.stylus is None:
                if self.region is None or self._told_uncalibrated:
                    return []
                self._told_uncalibrated = True
                return [self._err("collect", f"{STYLUS_MARKER} received but the stylus is not "
                                  "calibrated, nothing collected from it: run 'stylus-pivot "
                                  f"start' / 'stylus-pivot stop', or stream {STYLUS!r}")]
            if abs(np.linalg.det(M[:3, :3]) - 1.0) > 1e-3:
                return [self._err("receive", f"{STYLUS_MARKER} is not a rigid pose (rotation "
                                  "part not orthonormal); ignored: send the marker pose unscaled")]
            M = M.copy()
            M[:3, 3] = M[:3, :3] @ self.stylus.tip_offset + M[:3, 3]
            dev = STYLUS
        if dev == STYLUS:
            self.tip = M[:3, 3].copy()
            if self.region is not None:
                self._pending.setdefault(self.region, []).append(self.tip)
            return []
        if dev == FEMUR_MARKER:
            return self._record(self.poses, M, "pivot") if self.pivoting else []
        return [self._err("receive", f"unexpected TRANSFORM device {_q(dev)}; kneenav takes "
                          f"{STYLUS!r}, {STYLUS_MARKER!r} and {FEMUR_MARKER!r}")]

    def _record(self, poses: list, M: np.ndarray, what: str) -> list:
        """Keep one pose of a pivoting (at most MAX_PIVOT_POSES, said once)."""
        if len(poses) < MAX_PIVOT_POSES:
            poses.append(M)
        elif len(poses) == MAX_PIVOT_POSES:
            poses.append(None)  # said once; 'stop' uses the first ones
            return [self._err(what, f"recorded {MAX_PIVOT_POSES} poses, ignoring more: send "
                              f"'{what} stop'")]
        return []

    def _on_points(self, dev: str, msg) -> list:
        out = []
        try:
            P = np.asarray(msg.positions, dtype=float)
        except (TypeError, ValueError):
            raise KneenavError(f"POINT from {_q(dev)}: positions are not numbers (mm); "
                               "ignored") from None
        if P.shape == (3,):
            P = P[None]
        if P.ndim != 2 or P.shape[1] != 3 or len(P) == 0:
            raise KneenavError(f"POINT from {_q(dev)}: positions must be N x 3 coordinates (mm), "
                               f"got shape {P.shape}; ignored")
        groups = _per_point(msg.groups, len(P), f"POINT from {_q(dev)}: groups")
        names = _per_point(msg.names, len(P), f"POINT from {_q(dev)}: names")
        for p, g, nm in zip(P, groups, names, strict=True):
            if not np.isfinite(p).all():
                out.append(self._err("receive", f"POINT from {_q(dev)} has NaN/inf; ignored"))
                continue
            if g == "landmark":
                out += self._flush()
                try:
                    self.session.add_landmark(nm, p)
                except KneenavError as exc:  # the other points of the message still count
                    out.append(self._err("landmark", str(exc)))
                    continue
                out.append(self._ok("landmark", f"{nm} at {_fmt(p)}"))
                continue
            region = g if g else self.region
            if region is None:
                out.append(self._err("receive", "POINT without a region: send 'collect <region>' "
                                     "first or set the point's group to a region name"))
                continue
            if region not in REGIONS:
                out.append(self._err("receive", f"unknown region {_q(region)}; regions are "
                                     f"{', '.join(REGIONS)}"))
                continue
            self._pending.setdefault(region, []).append(p)
        return out

    def _flush(self) -> list:
        out = []
        pending, self._pending = self._pending, {}
        for region, pts in pending.items():
            try:
                n = self.session.add_points(region, np.vstack(pts))
            except KneenavError as exc:
                out.append(self._err("collect", str(exc)))
                continue
            except Exception as exc:  # e.g. the session file cannot be written
                out.append(self._internal(f"collect {region} ({len(pts)} points)", exc))
                continue
            if self.log:
                self.log(f"{region}: +{len(pts)} points ({n})")
        return out

    def _on_command(self, text: str) -> list:
        words = text.strip().split()
        if not words:
            return [self._err("command", f"empty command; commands are {', '.join(COMMANDS)}")]
        cmd, args = words[0].lower(), words[1:]
        try:
            fn = getattr(self, f"_cmd_{cmd.replace('-', '_')}", None) if cmd in COMMANDS else None
            if fn is None:
                return [self._err("command", f"unknown command {_q(words[0])}; commands are "
                                  f"{', '.join(COMMANDS)}")]
            return fn(args)
        except KneenavError as exc:
            return [self._err(cmd, str(exc))]
        except Exception as exc:
            return [self._internal(cmd, exc)]

    def _cmd_collect(self, args) -> list:
        if len(args) != 1:
            raise KneenavError("usage: collect <region> | collect stop")
        if args[0] in ("stop", "off", "none"):
            self.region = None
            return [self._ok("collect", "stopped")]
        if args[0] not in REGIONS:
            raise KneenavError(f"unknown region {_q(args[0])}; regions are {', '.join(REGIONS)}")
        self.region = args[0]
        self._told_uncalibrated = False
        n = len(self.session.regions.get(self.region, ()))
        return [self._ok("collect", f"{self.region} ({n} points so far)")]

    def _cmd_landmark(self, args) -> list:
        if len(args) not in (1, 4):
            raise KneenavError("usage: landmark <name> [x y z]")
        if len(args) == 4:
            try:
                p = np.array([float(a) for a in args[1:]])
            except ValueError:
                raise KneenavError("landmark coordinates must be numbers (mm)") from None
        elif self.tip is None:
            raise KneenavError(f"no stylus tip received yet: stream {STYLUS!r} first")
        else:
            p = self.tip
        self.region = None
        self.session.add_landmark(args[0], p)
        return [self._ok("landmark", f"{args[0]} at {_fmt(p)}")]

    def _cmd_pivot(self, args) -> list:
        if args == ["start"]:
            self.pivoting, self.poses = True, []
            return [self._ok("pivot", f"recording {FEMUR_MARKER}: circumduct the leg")]
        if args == ["stop"]:
            if not self.pivoting:
                raise KneenavError("pivot stop without pivot start")
            self.pivoting = False
            poses, self.poses = [P for P in self.poses if P is not None], []
            r = self.session.hip_center_from_pivoting(np.array(poses).reshape(-1, 4, 4))
            return [
                pyigtl.PointMessage(positions=[r.hip_center.tolist()], names=["hip_center"],
                                    device_name=HIP_CENTER),
                self._ok("pivot", f"hip centre {_fmt(r.hip_center)} from {r.n_poses} poses, "
                         f"RMS {r.rms_mm:.2f} mm, range {r.angular_range_deg:.0f} deg"),
            ]
        raise KneenavError("usage: pivot start | pivot stop")

    def _cmd_stylus_pivot(self, args) -> list:
        if args == ["start"]:
            self.stylus_pivoting, self.stylus_poses = True, []
            return [self._ok("stylus-pivot", f"recording {STYLUS_MARKER}: keep the tip in the "
                             "divot and tilt the stylus in a cone")]
        if args == ["stop"]:
            if not self.stylus_pivoting:
                raise KneenavError("stylus-pivot stop without stylus-pivot start")
            self.stylus_pivoting = False
            poses, self.stylus_poses = [P for P in self.stylus_poses if P is not None], []
            self.stylus = calibrate_stylus(np.array(poses).reshape(-1, 4, 4))
            return [self._ok("stylus-pivot", f"{self.stylus.summary()}; {STYLUS_MARKER} poses "
                             "now give the stylus tip")]
        raise KneenavError("usage: stylus-pivot start | stylus-pivot stop")

    def _cmd_register(self, args) -> list:
        self.region = None
        self._registered = True  # this pass takes no more messages (see _pass)
        # every point and landmark goes to disk while the method runs, and is on disk before
        # anything is shown (an fsync error: nothing is sent, the error is answered)
        durable = self.session.commit_started()
        try:
            res = self.session.register()
        finally:
            durable()
        q = self.session.quality()  # assessed inside register(): no extra work here
        how = f"({res.total_iterations} iterations, {1000 * res.total_time_s:.0f} ms)"
        quality = _string(json.dumps(q.to_dict()), QUALITY, 60_000)
        if not q.accepted:  # never show a rejected registration, nor anything made from it
            return [quality, self._err("register", f"registration rejected, no transforms "
                                       f"sent: {q.summary()} {how}")]
        out = [pyigtl.TransformMessage(self.session.atlas_to_patient(), device_name=REGISTRATION)]
        # At once, before its own journal record is synced (at the end of the batch): it is a
        # deterministic function of points and landmarks already on disk, and every earlier
        # change of the batch is on disk too (durable() above), so the earlier replies go first.
        if self._send_first(out[0]):
            out.pop()
        out += scene_messages(session_scene(self.session))
        out.append(quality)
        out.append(self._ok("register", f"{q.summary()} {how}"))
        return out

    def _cmd_quality(self, args) -> list:
        q = self.session.quality()
        return [_string(json.dumps(q.to_dict()), QUALITY, 60_000),
                self._ok("quality", q.summary())]

    def _cmd_verify(self, args) -> list:
        if self.tip is None:
            raise KneenavError(f"no stylus tip received yet: stream {STYLUS!r} first")
        return [self._ok("verify", self.session.verify(self.tip).summary())]

    def _cmd_status(self, args) -> list:
        extra = f"; collecting {self.region}" if self.region else ""
        extra += "".join(f"; {source()}" for source in list(self.status_sources))
        return [self._ok("status", self.session.status() + extra)]

    def _cmd_reset(self, args) -> list:
        self.session.reset()
        self.region, self.pivoting, self.poses = None, False, []
        self.stylus_pivoting, self.stylus_poses = False, []  # the stylus calibration stays
        return [self._ok("reset", "session cleared")]

    def _cmd_save(self, args) -> list:
        if self.session.path is None:
            raise KneenavError("this session has no file: start the server with --session FILE")
        return [self._ok("save", str(self.session.save()))]
