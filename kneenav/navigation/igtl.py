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
(any number of device names costs no memory), takes at most ``MAX_CLIENTS`` connections
and ``MAX_QUEUED`` unprocessed messages (then reading a socket waits: TCP backpressure); the
sockets, threads and queue are :mod:`kneenav.navigation.igtl_transport`, the wire format
:mod:`kneenav.navigation.igtl_wire`.

pyigtl keeps only the latest message per device name; :func:`attach_inbox` gives a client a
queue that keeps every message, in order (and remembers the latest message of at most
``MAX_DEVICES`` device names).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
import traceback

import numpy as np
import pyigtl

from ..errors import KneenavError
from .display import Scene, session_scene
from .igtl_transport import ERROR, MAX_QUEUED, _IGTLServer, _q, _string, attach_inbox
from .igtl_wire import ReceivedTransform, TransformBatch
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
COMMANDS = ("collect", "landmark", "pivot", "stylus-pivot", "register", "quality", "verify",
            "status", "reset", "save")
#: femur-marker poses one ``pivot start`` records at most (a pivoting needs a few hundred)
MAX_PIVOT_POSES = 20_000
#: longest a worker pass goes on taking messages that arrive while it runs (s) before it
#: commits and replies
PASS_S = 0.05
_logger = logging.getLogger(__name__)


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
                 host: str = "127.0.0.1", log=None, warm_up: bool = False) -> None:
        if not isinstance(session, NavigationSession):
            raise KneenavError(f"expected a NavigationSession, got {type(session).__name__}")
        self.session = session
        #: run the method once in the worker before listening (:meth:`NavigationSession.
        #: warm_up`): the first registration then costs what the next ones do
        self.warm_up = bool(warm_up)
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
        self._send_now = self._srv.send_message
        self._stop.clear()
        warmed = threading.Event()
        self._worker = threading.Thread(target=self._loop, args=(warmed,), name="kneenav-nav",
                                        daemon=True)
        self._worker.start()
        warmed.wait()  # in the worker's own thread (its per-thread closest-point state too)
        self._srv.start()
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

    def _loop(self, warmed: threading.Event) -> None:
        try:
            if self.warm_up:
                took = self.session.warm_up()
                if self.log:
                    self.log(f"warmed up in {took:.1f} s: the first registration costs what "
                             "the next ones do")
        except Exception:  # never keep the server from starting
            _logger.exception("kneenav navigation server: warm-up failed")
        finally:
            warmed.set()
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
