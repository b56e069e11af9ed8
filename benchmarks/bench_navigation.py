"""Latency from the last streamed stylus point to the received AtlasToReference TRANSFORM.

A real pyigtl client streams N simulated stylus points (MC22 right femur in a random
tracker pose) to the navigation server over loopback, then sends ``register``; the clock
runs from the moment the last point has been handed to the socket until the registration
TRANSFORM arrives. Two cases per N:

* cold: the first registration of a session (start from the landmark alignment);
* warm: 20 more points streamed into a registered session (warm start from the last fit).

Burst: 1,500 single-point POINT messages, with the session in memory and with a session
file (``--session``: every change journaled and fsync'd before its reply), two ways:

* ``burst``: all written to a raw socket at once, then ``status`` and ``register``: the time
  from the first point until the ``status`` reply (every point processed and durable:
  acknowledged) and from the last point until the registration TRANSFORM;
* ``acked``: each POINT followed by ``status``, waiting for its reply before the next (a
  client that needs every point acknowledged): the time until the last reply, then from
  ``register`` to the registration TRANSFORM.

Printed: medians and the ratio session file / memory.

Run:  python benchmarks/bench_navigation.py [--runs 10] [--burst-runs 5]
"""

from __future__ import annotations

import argparse
import socket
import struct
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pyigtl

from kneenav.navigation import NavigationSession
from kneenav.navigation import demo as sim
from kneenav.navigation.igtl import NavigationServer


def _regions(n: int) -> dict:
    k = n / sum(sim.DEMO_REGIONS.values())
    return {r: max(15, int(round(c * k))) for r, c in sim.DEMO_REGIONS.items()}


def _stream_and_register(client, region_points) -> float:
    for region, P in region_points.items():
        client.command(f"collect {region}")
        client.stylus(P)  # returns when the last message is on the socket
    t0 = time.perf_counter()
    client.send([pyigtl.StringMessage("register", device_name="KneenavCommand")])
    client.wait(("AtlasToReference", "KneenavError"))
    return time.perf_counter() - t0


def run_once(n: int, seed: int) -> tuple[float, float]:
    atlas = sim.demo_atlas()
    patient = sim.simulated_patient(seed)
    rng = np.random.default_rng(seed)
    with tempfile.TemporaryDirectory() as tmp:
        s = NavigationSession(atlas, "right", Path(tmp) / "s.json")
        hip = patient.to_reference(patient.landmarks.hip_center[None])[0]
        s.hip_center_from_pivoting(sim.circumduction_poses(hip, 200, 25.0, 0.3, rng))
        for name, p in sim.digitize_landmarks(patient, 1.0, rng).items():
            s.add_landmark(name, p)
        srv = NavigationServer(s, port=0).start()
        c = sim._Client(srv.port)
        try:
            pts = sim.digitize_regions(patient, _regions(n), 0.3, rng)
            cold = _stream_and_register(c, pts)
            more = sim.digitize_regions(patient, {"anterior": 20}, 0.3, rng)
            warm = _stream_and_register(c, more)
            c.wait(("KneenavStatus", "KneenavError"))
        finally:
            c.close()
            srv.stop()
    return cold, warm


class _Replies(threading.Thread):
    """Reads every reply from a raw socket: (arrival time, device name, text or None)."""

    def __init__(self, sock):
        super().__init__(daemon=True)
        self.sock, self.got, self.cond = sock, [], threading.Condition()
        self.status_at: list[float] = []  # arrival times of 'ok status' replies

    def _read(self, n):
        buf = b""
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                raise ConnectionError
            buf += chunk
        return buf

    def run(self):
        try:
            while True:
                f = pyigtl.MessageBase.parse_header(self._read(58))
                body = self._read(f["body_size"])
                text = None
                if f["message_type"] == "STRING":
                    n = struct.unpack("> H", body[2:4])[0]
                    text = body[4:4 + n].decode("ascii", "replace")
                with self.cond:
                    at = time.perf_counter()
                    self.got.append((at, f["device_name"], text))
                    if text is not None and text.startswith("ok status"):
                        self.status_at.append(at)
                    self.cond.notify_all()
        except (ConnectionError, OSError):
            pass

    def until(self, pred, timeout=300.0) -> float:
        """Arrival time of the first reply for which pred(device, text) holds."""
        with self.cond:
            if not self.cond.wait_for(lambda: any(pred(d, t) for _, d, t in self.got), timeout):
                raise TimeoutError("no reply")
            return next(at for at, d, t in self.got if pred(d, t))

    def status(self, k: int, timeout=300.0) -> float:
        """Arrival time of the k-th 'ok status' reply."""
        with self.cond:
            if not self.cond.wait_for(lambda: len(self.status_at) >= k, timeout):
                raise TimeoutError("no status reply")
            return self.status_at[k - 1]


def burst_once(n: int, seed: int, with_file: bool, acked: bool = False
               ) -> tuple[float, float, int]:
    """(s until all n points are acknowledged, s from the last point to the registration,
    points the server holds)."""
    atlas = sim.demo_atlas()
    patient = sim.simulated_patient(seed)
    rng = np.random.default_rng(seed)
    with tempfile.TemporaryDirectory() as tmp:
        s = NavigationSession(atlas, "right", Path(tmp) / "s.json" if with_file else None)
        hip = patient.to_reference(patient.landmarks.hip_center[None])[0]
        s.hip_center_from_pivoting(sim.circumduction_poses(hip, 200, 25.0, 0.3, rng))
        for name, p in sim.digitize_landmarks(patient, 1.0, rng).items():
            s.add_landmark(name, p)
        pts = sim.digitize_regions(patient, _regions(n), 0.3, rng)
        msgs = [pyigtl.PointMessage(positions=[p.tolist()], groups=region,
                                    device_name="Stylus").pack()
                for region, P in pts.items() for p in P]
        status, register = (pyigtl.StringMessage(c, device_name="KneenavCommand").pack()
                            for c in ("status", "register"))
        srv = NavigationServer(s, port=0).start()
        try:
            with socket.create_connection(("127.0.0.1", srv.port)) as sock:
                replies = _Replies(sock)
                replies.start()
                t0 = time.perf_counter()
                if acked:
                    for k, m in enumerate(msgs):
                        sock.sendall(m + status)
                        t_ack = replies.status(k + 1)
                    t_last = time.perf_counter()
                    sock.sendall(register)
                else:
                    sock.sendall(b"".join(msgs))
                    t_last = time.perf_counter()
                    sock.sendall(status + register)
                    t_ack = replies.status(1)
                t_reg = replies.until(lambda d, t: d in ("AtlasToReference", "KneenavError"))
                held = s.n_points
        finally:
            srv.stop()
    return t_ack - t0, t_reg - t_last, held


def burst(runs: int, n: int = 1500, acked: bool = False) -> None:
    how = "each acknowledged before the next" if acked else "written at once"
    print(f"\n{n} POINT messages, {how} (runs={runs})")
    print(f"{'session':>8} {'ack median ms':>14} {'last point -> registration median ms':>37}")
    med = {}
    for with_file in (False, True):
        ack, reg, held = zip(*(burst_once(n, seed, with_file, acked) for seed in range(runs)),
                             strict=True)
        assert set(held) == {sum(_regions(n).values())}, held
        med[with_file] = (np.median(ack), np.median(reg))
        print(f"{'file' if with_file else 'memory':>8} {1000 * med[with_file][0]:>14.1f} "
              f"{1000 * med[with_file][1]:>37.1f}")
    print(f"{'ratio':>8} {med[True][0] / med[False][0]:>14.2f} "
          f"{med[True][1] / med[False][1]:>37.2f}   (session file / memory)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--burst-runs", type=int, default=5)
    ap.add_argument("--burst-only", action="store_true")
    args = ap.parse_args()
    if args.burst_only:
        burst_once(300, 999, True)  # warm-up
        burst(args.burst_runs)
        burst(args.burst_runs, acked=True)
        return
    run_once(300, 999)  # warm-up: atlas, detection, imports
    head = f"{'points':>7} {'case':>5} {'median ms':>10} {'p90 ms':>8} {'min ms':>7}"
    print(f"{head}  (runs={args.runs})")
    for n in (300, 1000):
        cold, warm = zip(*(run_once(n, seed) for seed in range(args.runs)), strict=True)
        for name, v in (("cold", cold), ("warm", warm)):
            v = 1000 * np.array(v)
            print(f"{n:>7} {name:>5} {np.median(v):>10.1f} {np.percentile(v, 90):>8.1f} "
                  f"{v.min():>7.1f}")
    burst(args.burst_runs)
    burst(args.burst_runs, acked=True)


if __name__ == "__main__":
    main()
