"""The OpenIGTLink transport of the navigation server: the listening socket, one reading
thread per client (TRANSFORM runs parsed at once, every other message checked and unpacked
in order), the queue to the server's worker, and replies sent to every client. The
protocol itself (what a message means, the replies) is :class:`kneenav.navigation.igtl.
NavigationServer`; this module knows only the device of its error replies, :data:`ERROR`.
"""

from __future__ import annotations

import logging
import queue
import socket
import socketserver
import struct
import threading
import time
from collections import OrderedDict

import pyigtl
from pyigtl.comm import OpenIGTLinkBase
from pyigtl.messages import CRC64, MessageBase

from .igtl_wire import TransformBatch, _Closed, _Reader, _Stalled, parse_header

__all__ = ["attach_inbox", "safe_text", "ERROR", "MAX_CLIENTS", "MAX_QUEUED", "MAX_BODY_BYTES",
           "ACCEPTED_TYPES", "MAX_DEVICES", "MAX_ECHO_CHARS", "TRANSFORM_BATCH"]

#: the device of every error STRING the server sends
ERROR = "KneenavError"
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
#: longest text (characters) echoed back in a STRING reply
MAX_ECHO_CHARS = 4000
#: most TRANSFORMs handed to the worker as one queue item
TRANSFORM_BATCH = 64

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
