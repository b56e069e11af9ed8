"""Latency from the last streamed stylus point to the received AtlasToReference TRANSFORM.

Main measurement (the default; issue 12's OpenIGTLink target): ``kneenav
serve --session FILE`` runs as its own process (as beside a tracker), once from this
checkout and, with ``--baseline TREE`` (e.g. ``/work/main``), once from another source tree,
the two measured in alternation in the same run. A raw-socket client plays the tracker and
Slicer: per run ``reset``, the digitized landmarks, then N stylus tips (TRANSFORMs, the
simulated MC22 right femur in a random pose) with the ``collect`` commands, written to the
socket at once, then ``register``; the clock runs from the moment the last point has been
handed to the socket until AtlasToReference arrives (cold: the first registration). Then 20
more points and ``register`` again (warm start). Then (``acked``) the first registration again
with the clock started only once the server has taken every point (a ``status`` reply): the
case of a tracker streaming at its own rate, which the server keeps up with. The server
times the method itself (stages, basin check, verdict: ``run_method``) and prints it; the
rest is the overhead (receiving, journaling and fsync, replying). Printed: median, p90 and
the ratio checkout / baseline of each.

Older in-process measurements (``--in-process``): a pyigtl client (whose own thread polls with
10 ms timeouts) streams the points and sends ``register``, cold and warm.

Burst: 1,500 single-point POINT messages, with the session in memory and with a session
file (``--session``: every change journaled and fsync'd before its reply), two ways:

* ``burst``: all written to a raw socket at once, then ``status`` and ``register``: the time
  from the first point until the ``status`` reply (every point processed and durable:
  acknowledged) and from the last point until the registration TRANSFORM;
* ``acked``: each POINT followed by ``status``, waiting for its reply before the next (a
  client that needs every point acknowledged): the time until the last reply, then from
  ``register`` to the registration TRANSFORM.

Printed: medians and the ratio session file / memory.

Stages (``--stages``): the method as the server calls it, in this process, stage by stage.

First (``--first``): the first registration of each of ``--runs`` freshly started servers (the
main measurement warms its servers up first; the OR's first registration is the one that
counts).

Run:  python benchmarks/bench_navigation.py [--runs 10] [--baseline /work/main]
      python benchmarks/bench_navigation.py --stages [--runs 3]
      python benchmarks/bench_navigation.py --first [--runs 6] [--baseline /work/main]
      python benchmarks/bench_navigation.py --in-process [--runs 10] [--burst-runs 5]
"""

from __future__ import annotations

import argparse
import os
import socket
import struct
import subprocess
import sys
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

    def until(self, pred, timeout=300.0, start: int = 0) -> float:
        """Arrival time of the first reply (from the ``start``-th) for which pred(device,
        text) holds."""
        with self.cond:
            if not self.cond.wait_for(
                    lambda: any(pred(d, t) for _, d, t in self.got[start:]), timeout):
                raise TimeoutError("no reply")
            return next(at for at, d, t in self.got[start:] if pred(d, t))

    def text_after(self, start: int, pred, timeout=300.0) -> str:
        """The first STRING text (from the ``start``-th reply) for which pred(text) holds."""
        ok = lambda: [t for _, _, t in self.got[start:] if t is not None and pred(t)]  # noqa: E731
        with self.cond:
            if not self.cond.wait_for(ok, timeout):
                raise TimeoutError("no reply")
            return ok()[0]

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



# ---------------------------------------------------------------- out-of-process latency
_ROOT = Path(__file__).resolve().parents[1]
#: runs ``kneenav serve`` with run_method timed (the whole method: stages, basin check and
#: verdict) and each time printed as a ``method_ms`` line
_SERVE = """
import sys, time
import kneenav.navigation.session as s
_run = s.run_method
def timed(*a, **k):
    t = time.perf_counter()
    try:
        return _run(*a, **k)
    finally:
        print("method_ms", 1000 * (time.perf_counter() - t), flush=True)
s.run_method = timed
from kneenav.cli import main
sys.exit(main(["serve"] + sys.argv[1:]))
"""


def _free_port() -> int:
    with socket.socket() as so:
        so.bind(("127.0.0.1", 0))
        return so.getsockname()[1]


class _Served:
    """``kneenav serve`` from source tree ``tree`` in its own process, and a raw client."""

    def __init__(self, tree: Path, tmp: Path, label: str):
        self.label, self.port = label, _free_port()
        env = dict(os.environ, PYTHONPATH=str(tree))
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _SERVE, "--port", str(self.port), "--session",
             str(tmp / f"{label}.json")], env=env, cwd=str(tree),
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        self.method_ms: list[float] = []
        threading.Thread(target=self._read_log, daemon=True).start()
        t0 = time.time()
        while True:
            try:
                self.sock = socket.create_connection(("127.0.0.1", self.port))
                break
            except OSError:
                if self.proc.poll() is not None or time.time() - t0 > 120:
                    raise RuntimeError(f"the {label} server did not start") from None
                time.sleep(0.1)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.replies = _Replies(self.sock)
        self.replies.start()

    def _read_log(self) -> None:
        for line in self.proc.stdout:
            if line.startswith("method_ms "):
                self.method_ms.append(float(line.split()[1]))

    def command(self, text: str) -> bytes:
        return pyigtl.StringMessage(text, device_name="KneenavCommand").pack()

    def register(self, data: bytes, acked: bool = False) -> tuple[float, float]:
        """Write ``data`` (points) then ``register``; (s from the last point to the
        AtlasToReference, ms the server spent in the method). ``acked``: wait until the
        server has taken every point (a ``status`` reply) before the clock starts, as when
        the tracker streams at its own rate and the server keeps up."""
        k, m = len(self.replies.got), len(self.method_ms)
        self.sock.sendall(data)
        if acked:
            self.sock.sendall(self.command("status"))
            self.replies.until(lambda d, x: x is not None and x.startswith("ok status"),
                               start=k)
        t_last = time.perf_counter()
        self.sock.sendall(self.command("register"))
        t = self.replies.until(lambda d, x: d in ("AtlasToReference", "KneenavError"), start=k)
        text = self.replies.text_after(k, lambda x: x.startswith(("ok register", "error")))
        if not text.startswith("ok register"):
            raise RuntimeError(f"{self.label}: {text}")
        t0 = time.time()
        while len(self.method_ms) == m and time.time() - t0 < 10:  # the log pipe may lag
            time.sleep(0.001)
        return t - t_last, sum(self.method_ms[m:])

    def close(self) -> None:
        self.sock.close()
        self.proc.terminate()
        self.proc.wait(10)


def _tips(regions: dict) -> bytes:
    out = []
    for region, P in regions.items():
        out.append(pyigtl.StringMessage(f"collect {region}", device_name="Cmd").pack())
        for p in P:
            M = np.eye(4)
            M[:3, 3] = p
            out.append(pyigtl.TransformMessage(M, device_name="StylusTipToReference").pack())
    out.append(pyigtl.StringMessage("collect stop", device_name="Cmd").pack())
    return b"".join(out)


def _setup(srv: _Served, patient, rng) -> None:
    hip = patient.to_reference(patient.landmarks.hip_center[None])[0]
    lms = dict(sim.digitize_landmarks(patient, 1.0, rng), hip_center=hip + rng.normal(0, 1, 3))
    setup = [srv.command("reset")] + [
        srv.command(f"landmark {k} " + " ".join(f"{v:.6f}" for v in p)) for k, p in lms.items()]
    k = len(srv.replies.got)
    srv.sock.sendall(b"".join(setup) + srv.command("status"))
    srv.replies.until(lambda d, x: x is not None and x.startswith("ok status"), start=k)


#: the cases of one run, in order: (name, description)
CASES = (("cold", "first registration, the points written at once just before 'register'"),
         ("warm", "20 more points written at once, then 'register' (warm start)"),
         ("acked", "first registration, every point taken before 'register' (streamed)"))


def latency_once(srv: _Served, n: int, seed: int) -> list[tuple[float, float]]:
    patient = sim.simulated_patient(seed)
    rng = np.random.default_rng(seed)
    _setup(srv, patient, rng)
    pts = _tips(sim.digitize_regions(patient, _regions(n), 0.3, rng))
    out = [srv.register(pts),
           srv.register(_tips(sim.digitize_regions(patient, {"anterior": 20}, 0.3, rng)))]
    _setup(srv, patient, rng)
    out.append(srv.register(pts, acked=True))
    return out


def latency(runs: int, n: int, baseline: Path | None) -> None:
    trees = [("checkout", _ROOT)] + ([("baseline", baseline)] if baseline else [])
    with tempfile.TemporaryDirectory() as tmp:
        servers = [_Served(t, Path(tmp), label) for label, t in trees]
        try:
            for srv in servers:
                latency_once(srv, 300, 999)  # warm-up
            res = {s.label: [] for s in servers}
            for seed in range(runs):
                for srv in servers if seed % 2 == 0 else servers[::-1]:
                    res[srv.label].append(latency_once(srv, n, seed))
        finally:
            for srv in servers:
                srv.close()
    print(f"\nlast streamed point -> AtlasToReference received, {n} points, server in its own "
          f"process (runs={runs}; ms)")
    print(f"{'server':>9} {'case':>5} {'median':>7} {'p90':>7} {'method':>13} "
          f"{'overhead median':>16} {'overhead p90':>13}")
    med = {}
    for label, rows in res.items():
        a = np.array(rows)  # runs x cases x (s, method ms)
        for i, (case, _) in enumerate(CASES):
            lat, reg = 1000 * a[:, i, 0], a[:, i, 1]
            over = lat - reg
            med[label, case] = (np.median(lat), np.median(over))
            print(f"{label:>9} {case:>5} {np.median(lat):>7.1f} {np.percentile(lat, 90):>7.1f} "
                  f"{np.median(reg):>13.1f} {np.median(over):>16.1f} "
                  f"{np.percentile(over, 90):>13.1f}")
    if baseline:
        for case, _ in CASES:
            (a, oa), (b, ob) = med["checkout", case], med["baseline", case]
            print(f"{'ratio':>9} {case:>5} {a / b:>7.2f} {'':>7} {'':>13} {oa / ob:>16.2f}   "
                  "(checkout / baseline)")
    for case, what in CASES:
        print(f"  {case}: {what}")


def first(runs: int, n: int, baseline: Path | None) -> None:
    """The first registration of a freshly started ``kneenav serve`` (what the benchmark's
    warm-up run hides, and what the OR waits for): ``runs`` fresh servers per source tree,
    in alternation; median and max, ms."""
    trees = [("checkout", _ROOT)] + ([("baseline", baseline)] if baseline else [])
    res: dict = {label: [] for label, _ in trees}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(runs):
            for label, tree in trees if k % 2 == 0 else trees[::-1]:
                srv = _Served(tree, Path(tmp), f"{label}{k}")
                try:
                    res[label].append(latency_once(srv, n, k)[0])
                finally:
                    srv.close()
    print(f"\nfirst registration of a fresh server, {n} points (runs={runs}; ms)")
    for label, rows in res.items():
        lat, method = 1000 * np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
        print(f"{label:>9} median {np.median(lat):7.1f} max {lat.max():7.1f}   method median "
              f"{np.median(method):7.1f}")


def stages(runs: int, n: int) -> None:
    """Where the method's time goes as the server calls it (in this process, the demo
    patient, n points): each stage alone, median thread CPU and wall (ms), then the whole
    method sequential and with ``overlap=True`` (the navigation setting)."""
    from kneenav.method import check_basin, initial_alignment, run_method
    from kneenav.method.pipeline import rigid_stage
    from kneenav.method.verdict import assess
    from kneenav.navigation.display import session_scene
    from kneenav.registration import next_stage

    atlas = sim.demo_atlas()
    S, alm = atlas.surface, atlas.landmarks
    cases = []
    for seed in range(1, 7):
        patient, rng = sim.simulated_patient(seed), np.random.default_rng(seed)
        s = NavigationSession(atlas, "right")
        hip = patient.to_reference(patient.landmarks.hip_center[None])[0]
        s.hip_center_from_pivoting(sim.circumduction_poses(hip, 200, 25.0, 0.3, rng))
        for name, p in sim.digitize_landmarks(patient, 1.0, rng).items():
            s.add_landmark(name, p)
        for region, P in sim.digitize_regions(patient, _regions(n), 0.3, rng).items():
            s.add_points(region, P)
        s.register()  # warm: kernels, trees, trackers
        cases.append(s)
    rows: dict = {}

    def timed(name, f):
        w, c = time.perf_counter(), time.thread_time()
        out = f()
        rows.setdefault(name, []).append((time.perf_counter() - w, time.thread_time() - c))
        return out

    def one(s) -> None:
        P, labels, lm = s.points(), s._labels(), s.patient_landmarks()
        T0 = timed("initial alignment", lambda: initial_alignment(lm, alm))
        r = timed("rigid stage", lambda: rigid_stage(P, S, T0))
        r, _ = timed("basin check (2 restarts, sequential)", lambda: check_basin(P, S, r, alm))
        a = timed("affine stage", lambda: next_stage(P, S, r, "affine"))
        timed("verdict", lambda: assess(a, P, S, labels=labels))
        timed("run_method, sequential", lambda: run_method(P, atlas, labels=labels,
                                                           landmarks=lm))
        timed("run_method, overlap=True (server)", lambda: run_method(
            P, atlas, labels=labels, landmarks=lm, overlap=True))
        timed("scene (after the transform is sent)", lambda: session_scene(s))

    for _ in range(runs):
        for s in cases:
            one(s)
    print(f"the method's stages, {n} points, {len(cases)} patients x {runs} runs "
          "(median ms; CPU = this thread only)")
    print(f"  {'stage':<40}{'wall':>8}{'CPU':>8}")
    for name, v in rows.items():
        v = 1000 * np.array(v)
        print(f"  {name:<40}{np.median(v[:, 0]):>8.1f}{np.median(v[:, 1]):>8.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--baseline", type=Path, help="another source tree to compare with")
    ap.add_argument("--in-process", action="store_true", help="the older measurements")
    ap.add_argument("--burst-runs", type=int, default=5)
    ap.add_argument("--burst-only", action="store_true")
    ap.add_argument("--stages", action="store_true",
                    help="instead: where the method's time goes, stage by stage (in-process)")
    ap.add_argument("--first", action="store_true",
                    help="instead: the first registration of freshly started servers")
    args = ap.parse_args()
    if args.first:
        first(args.runs, args.points, args.baseline)
        return
    if args.stages:
        stages(args.runs, args.points)
        return
    if not args.in_process and not args.burst_only:
        latency(args.runs, args.points, args.baseline)
        return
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
