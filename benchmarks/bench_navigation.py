"""Latency from the last streamed stylus point to the received AtlasToReference TRANSFORM.

A real pyigtl client streams N simulated stylus points (MC22 right femur in a random
tracker pose) to the navigation server over loopback, then sends ``register``; the clock
runs from the moment the last point has been handed to the socket until the registration
TRANSFORM arrives. Two cases per N:

* cold: the first registration of a session (start from the landmark alignment);
* warm: 20 more points streamed into a registered session (warm start from the last fit).

Run:  python benchmarks/bench_navigation.py [--runs 10]
"""

from __future__ import annotations

import argparse
import tempfile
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    args = ap.parse_args()
    run_once(300, 999)  # warm-up: atlas, detection, imports
    head = f"{'points':>7} {'case':>5} {'median ms':>10} {'p90 ms':>8} {'min ms':>7}"
    print(f"{head}  (runs={args.runs})")
    for n in (300, 1000):
        cold, warm = zip(*(run_once(n, seed) for seed in range(args.runs)), strict=True)
        for name, v in (("cold", cold), ("warm", warm)):
            v = 1000 * np.array(v)
            print(f"{n:>7} {name:>5} {np.median(v):>10.1f} {np.percentile(v, 90):>8.1f} "
                  f"{v.min():>7.1f}")


if __name__ == "__main__":
    main()
