"""Registration speed and accuracy: kneenav vs the peers a user would otherwise pick.

Problem: N points digitized (0.3 mm noise) on the distal femur of the default atlas
(LHDL CT femur, 35,213 vertices), moved by a known rigid transform, started from the
method's sensitivity perturbation (15 deg about a random axis through the knee, 10 mm
along it). Each method runs the same problems; we report the median time over the runs
and the worst rotation / knee-point error against the known transform, plus ratios to
kneenav's rigid stage measured in the same process (this machine is noisy).

    python benchmarks/bench_registration.py [--runs 5] [--sizes 200 1000 5000] [--no-peers]

Peers need the ``bench`` extra (open3d, small-gicp); Open3D also needs libusb-1.0-0.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from scipy.spatial import cKDTree

import kneenav
from kneenav import transforms as tf


def distal_sampler(atlas):
    """Digitization regions of the atlas if the anatomy module provides them, else 60 mm."""
    surface = atlas.surface
    try:
        from kneenav.anatomy.regions import digitization_points

        lm = atlas.require_landmarks()

        def sample(n, rng):
            return digitization_points(surface, lm, n=n, rng=rng), lm.knee_center

        return sample, "method's digitization regions"
    except Exception:  # noqa: BLE001 - fall back to a geometric distal cap
        V = surface.vertices
        fm = (V[:, 2] < V[:, 2].min() + 60.0)[surface.faces].all(axis=1)

        def sample(n, rng):
            P = surface.sample(n, rng, fm)
            return P, P.mean(axis=0)

        return sample, "distal 60 mm of the femur"


def with_engine(S, engine, fn):
    """Run fn with S's closest-point queries answered by ``engine`` (same process)."""
    S.tracker = engine.tracker  # instance attribute shadows the method
    try:
        return fn()
    finally:
        del S.tracker


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def errors(T_est, T_true, knee):
    E = T_est @ tf.invert(T_true)
    return tf.rotation_angle_deg(E), float(np.linalg.norm(tf.apply(E, knee[None])[0] - knee))


def peers(atlas):
    """Peer methods as name -> fn(data, init) -> 4 x 4 (data -> atlas)."""
    out = {}
    V = atlas.surface.vertices
    Nv = atlas.surface.vertex_normals
    try:
        import open3d as o3d

        tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(V)))
        tgt.normals = o3d.utility.Vector3dVector(np.array(Nv))
        crit = o3d.pipelines.registration.ICPConvergenceCriteria(
            relative_fitness=1e-8, relative_rmse=1e-8, max_iteration=100)

        def o3d_icp(method):
            def run(data, init):
                src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(data)))
                r = o3d.pipelines.registration.registration_icp(src, tgt, 20.0, init, method,
                                                                 crit)
                return np.asarray(r.transformation)
            return run

        reg = o3d.pipelines.registration
        out["open3d point-to-point"] = o3d_icp(reg.TransformationEstimationPointToPoint())
        out["open3d point-to-plane"] = o3d_icp(reg.TransformationEstimationPointToPlane())
    except Exception as exc:  # noqa: BLE001
        print(f"(open3d unavailable: {exc})")
    try:
        import small_gicp

        tgt_pc, tgt_tree = small_gicp.preprocess_points(V, downsampling_resolution=0.25)

        def sg(kind):
            def run(data, init):
                src, _ = small_gicp.preprocess_points(data, downsampling_resolution=0.25)
                r = small_gicp.align(tgt_pc, src, tgt_tree, init, registration_type=kind,
                                     max_correspondence_distance=20.0, num_threads=2,
                                     max_iterations=100)
                return np.asarray(r.T_target_source)
            return run

        out["small_gicp point-to-plane"] = sg("PLANE_ICP")
    except Exception as exc:  # noqa: BLE001
        print(f"(small_gicp unavailable: {exc})")
    import trimesh

    def trimesh_icp(data, init):
        T, _, _ = trimesh.registration.icp(data, atlas.surface.mesh, initial=init,
                                           threshold=1e-6, max_iterations=60)
        return T

    out["trimesh icp"] = trimesh_icp
    return out


class LibiglEngine:
    """Today's engine before issue 12: libigl's AABB tree, the same for every query."""

    def __init__(self, S):
        import igl

        self.V, self.F = S.vertices, S.faces
        self.tree = igl.AABB()
        self.tree.init(self.V, self.F)

    def query(self, P):
        sq, tri, C = self.tree.squared_distance(self.V, self.F, np.ascontiguousarray(P))
        return np.asarray(sq), np.asarray(tri, dtype=np.int64), np.asarray(C)

    def tracker(self, n):
        return self


def first_use_s() -> float:
    """Seconds from a fresh interpreter to its first exact query (numba loads its cache)."""
    import subprocess
    import sys

    code = ("import time; t=time.perf_counter(); import numpy as np, kneenav; "
            "S=kneenav.Surface(np.eye(3)*50, [[0,1,2]], check_units=False); "
            "S.closest_raw(np.zeros((1,3))); print(time.perf_counter()-t)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    return float(out.stdout.split()[-1])


def bench_engines(atlas, rng, runs):
    """Closest-point engines, 1,000 queries within a few mm of the surface, in one process.

    The ICP rows are what an ICP iteration asks: the same points moved rigidly by a step
    (mm, at the points) after the previous query, as kneenav's Tracker answers them."""
    from kneenav.transforms import apply, rotation_about_axis

    S = atlas.surface
    q = S.vertices[rng.choice(len(S.vertices), 1000)] + rng.normal(scale=1.0, size=(1000, 3))
    q = np.ascontiguousarray(q)
    igl_engine = LibiglEngine(S)
    exact = np.sqrt(igl_engine.query(q)[0])
    rows = []

    def row(name, fn, reps, dist=None):
        ts = [timed(fn)[1] for _ in range(reps)]
        err = float("nan") if dist is None else float(np.max(np.abs(dist - exact)))
        rows.append((name, statistics.median(ts), err))

    row("libigl AABB (kneenav before #12)", lambda: igl_engine.query(q), runs * 4, exact)
    S.closest_raw(q)  # build the tree
    row("kneenav tree, cold (numba)", lambda: S.tree.query(q), runs * 4,
        np.sqrt(S.tree.query(q)[0]))
    c = q.mean(axis=0)
    for step in (0.05, 0.5):
        ang = np.degrees(step / 40.0)  # a rotation moving points 40 mm out by `step` mm
        R = rotation_about_axis(np.array([0.0, 0.6, 0.8]), ang, c)
        track = S.tree.tracker(len(q))
        states = [q]
        for _ in range(runs * 4 + 3):
            states.append(apply(R, states[-1]))
        for P in states[:3]:
            track.query(P)
        ts = [timed(lambda P=P, track=track: track.query(P))[1]
              for P in states[3:3 + runs * 4]]
        sq = track.query(states[-1])[0]
        ref = np.sqrt(igl_engine.query(states[-1])[0])
        rows.append((f"kneenav Tracker, ICP step {step} mm", statistics.median(ts),
                     float(np.max(np.abs(np.sqrt(sq) - ref)))))
        ts = [timed(lambda P=P: igl_engine.query(P))[1] for P in states[3:3 + runs * 4]]
        rows.append((f"libigl AABB, same step {step} mm", statistics.median(ts), 0.0))
    kd = cKDTree(S.vertices)
    row("nearest vertex (scipy cKDTree)", lambda: kd.query(q), runs * 4, kd.query(q)[0])
    import trimesh

    row("trimesh proximity.closest_point",
        lambda: trimesh.proximity.closest_point(S.mesh, q), 2)
    try:
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(S.vertices.astype(np.float32)),
                            o3d.core.Tensor(S.faces.astype(np.uint32)))
        qt = o3d.core.Tensor(q.astype(np.float32))
        d_o = np.linalg.norm(scene.compute_closest_points(qt)["points"].numpy() - q, axis=1)
        row("open3d RaycastingScene (float32)", lambda: scene.compute_closest_points(qt),
            runs * 4, d_o)
    except Exception as exc:  # noqa: BLE001
        print(f"(open3d scene unavailable: {exc})")
    base = rows[0][1]
    print("\nClosest-point engines, 1,000 queries (median; error: largest |distance - "
          "libigl's| in mm, nan where not computed):")
    print(f"  {'engine':<40}{'ms':>8}{'x libigl':>10}{'max error mm':>14}")
    for name, t, err in rows:
        print(f"  {name:<40}{t * 1e3:>8.3f}{t / base:>10.2f}{err:>14.2e}")
    print(f"  first exact query in a fresh process (import kneenav + numba cache load): "
          f"{first_use_s():.2f} s")


def with_settings(fn, tracker=None, plane_mm=None):
    """Run fn with ICP's tracker kind and/or point-to-plane step cap changed (same process)."""
    import importlib

    from kneenav import closest

    icp = importlib.import_module("kneenav.registration.icp")
    old = closest.TRACKER_KIND, icp.PLANE_SWITCH_MM, icp.PLANE_MAX_MOVE_MM
    if tracker is not None:
        closest.TRACKER_KIND = tracker
    if plane_mm is not None:
        icp.PLANE_SWITCH_MM = icp.PLANE_MAX_MOVE_MM = plane_mm
    try:
        return fn()
    finally:
        closest.TRACKER_KIND, icp.PLANE_SWITCH_MM, icp.PLANE_MAX_MOVE_MM = old


def bench_icp_queries(atlas, sampler, runs, n=1000):
    """The closest-point queries ICP really asks (recorded from ``runs`` rigid registrations
    of distinct problems), replayed per engine: ms per 1,000-point query (CPU time, robust to
    the other sessions' load), the grid with no cells yet (as a first registration meets it)
    and with its cells built."""
    from kneenav.closest_grid import CandidateGrid

    S = atlas.surface
    seqs = []
    for run in range(runs):
        r = np.random.default_rng([n, 100 + run])
        P, knee = sampler(n, r)
        data = P + r.normal(scale=0.3, size=P.shape)
        seq = []
        orig = S.tracker

        def rec(m, seq=seq, orig=orig):
            t = orig(m)

            class Rec:
                def query(self, Q, ties=None):
                    seq.append(np.array(Q))
                    return t.query(Q, ties)
            return Rec()
        S.tracker = rec
        try:
            kneenav.register(data, S, tf.perturbation(r, knee, 15.0, 10.0), model="rigid")
        finally:
            del S.tracker
        seqs.append(seq)
    tree = S.tree
    CandidateGrid(tree, build_after=0).query(seqs[0][0][:2], np.full(2, -1, np.int64),
                                             np.empty(2), np.empty(2, np.int64),
                                             np.empty((2, 3)))  # compile / load the kernel
    nq = sum(len(q) for q in seqs)
    rows = []

    def replay(name, make, reps=1):
        best = np.inf
        for _ in range(reps):
            engines = [make() for _ in seqs]
            t0 = time.process_time()
            for eng, seq in zip(engines, seqs, strict=True):
                for Q in seq:
                    eng(Q)
            best = min(best, time.process_time() - t0)
        rows.append((name, best / nq))

    replay("tree, cold (no warm start)", lambda: (lambda Q: tree.query(Q, ties=False)))
    def list_engine():
        t = tree.tracker(n, "list")
        return lambda Q: t.query(Q, ties=False)
    replay("Tracker (per-point lists)", list_engine, 2)
    grid = CandidateGrid(tree)

    def grid_engine():
        prev = np.full(n, -1, np.int64)
        out = np.empty(n), np.empty(n, np.int64), np.empty((n, 3))
        return lambda Q: grid.query(Q, prev, *out)
    replay("grid, no cells yet (builds them)", grid_engine)
    t_built = grid.nbytes
    replay("grid, cells built", grid_engine, 2)
    replay("libigl ties settled (break_ties)",
           lambda: (lambda Q: tree.break_ties(Q, *tree.query(Q, ties=False))))
    print(f"\nICP's own queries ({nq} of {n} points from {runs} rigid registrations, CPU ms "
          f"per query):")
    for name, t in rows:
        print(f"  {name:<40}{t * 1e3:>8.3f}")
    print(f"  (grid: {grid.n_cells} cells, {int(grid.st[1])} list entries, "
          f"{t_built / 1e6:.0f} MB; cell {grid.geo[3]:g} mm, band {grid.geo[4]:g} mm; "
          "the last row includes the kernel's query)")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--sizes", type=int, nargs="+", default=[200, 1000, 5000])
    ap.add_argument("--no-peers", action="store_true")
    ap.add_argument("--noise", type=float, default=0.3)
    args = ap.parse_args(argv)

    builds = []
    for _ in range(5):
        atlas, t = timed(kneenav.load_default_atlas)
        builds.append(t)
    S = atlas.surface
    t_index = statistics.median(
        [timed(lambda: kneenav.Surface(S.vertices, S.faces))[1] for _ in range(5)])
    print(f"atlas: {S}; Surface build incl. AABB index {t_index * 1e3:.0f} ms (median of 5); "
          f"load_default_atlas {statistics.median(builds) * 1e3:.0f} ms")
    sampler, where = distal_sampler(atlas)
    print(f"points: {where}, {args.noise} mm noise; start: 15 deg / 10 mm perturbation; "
          f"{args.runs} runs per row")
    rng = np.random.default_rng(2026)
    bench_engines(atlas, rng, args.runs)
    bench_icp_queries(atlas, sampler, args.runs)
    peer_fns = {} if args.no_peers else peers(atlas)
    igl_engine = LibiglEngine(S)

    for n in args.sizes:
        problems = []
        for run in range(args.runs):
            r = np.random.default_rng([n, run])
            P, knee = sampler(n, r)
            T_true = tf.rotation_about_axis(tf.random_unit_vector(r), 25.0, knee)
            T_true[:3, 3] += r.uniform(-20, 20, 3)
            clean = tf.apply(tf.invert(T_true), P)
            data = clean + r.normal(scale=args.noise, size=P.shape)
            init = tf.perturbation(r, knee, 15.0, 10.0) @ T_true
            problems.append((data, init, T_true, knee, P, clean))
        methods = {
            "kneenav rigid+affine": lambda d, i: kneenav.register(d, S, i).transform,
            "kneenav rigid": lambda d, i: kneenav.register(d, S, i, model="rigid").transform,
            "kneenav rigid, plain ICP": lambda d, i: kneenav.rigid_icp(
                d, S, i, accelerate=None).transform,
            "kneenav rigid, grid tracker": lambda d, i: with_settings(
                lambda: kneenav.register(d, S, i, model="rigid").transform, tracker="grid"),
            "kneenav rigid, plane <= 8 mm": lambda d, i: with_settings(
                lambda: kneenav.register(d, S, i, model="rigid").transform, plane_mm=8.0),
            "kneenav rigid+affine, pl<=8": lambda d, i: with_settings(
                lambda: kneenav.register(d, S, i).transform, plane_mm=8.0),
            "kneenav rigid, libigl engine": lambda d, i: with_engine(
                S, igl_engine, lambda: kneenav.register(d, S, i, model="rigid").transform),
            "kneenav rigid+affine, libigl": lambda d, i: with_engine(
                S, igl_engine, lambda: kneenav.register(d, S, i).transform),
        }
        methods.update({k: v for k, v in peer_fns.items()
                        if not (k == "trimesh icp" and n > 1000)})
        rows = []
        for name, fn in methods.items():
            ts, rot, pos = [], [], []
            reps = problems if name != "trimesh icp" else problems[:3]
            for data, init, T_true, knee, P, clean in reps:
                T, t = timed(lambda fn=fn, data=data, init=init: fn(data, init))
                ts.append(t)
                if "affine" in name:  # not rigid: score where the true points land
                    err_pts = np.linalg.norm(tf.apply(T, clean) - P, axis=1)
                    rot.append(float("nan"))
                    pos.append(float(np.sqrt(np.mean(err_pts**2))))
                else:
                    a, b = errors(T, T_true, knee)
                    rot.append(a)
                    pos.append(b)
            rows.append((name, statistics.median(ts), rot, pos))
        base = dict((r[0], r[1]) for r in rows)["kneenav rigid"]
        print(f"\nN = {n} points")
        print(f"  {'method':<28}{'median ms':>10}{'x kneenav rigid':>16}"
              f"{'max rot err deg':>16}{'max knee err mm':>16}")
        for name, t, rot, pos in rows:
            rot_s = "   (affine)" if np.isnan(rot).all() else f"{max(rot):.3f}"
            print(f"  {name:<28}{t * 1e3:>10.1f}{t / base:>16.2f}{rot_s:>16}{max(pos):>16.3f}")
        print("  (affine row: knee column is the largest RMS distance, over runs, of the "
              "noise-free points mapped by the affine result from their true atlas positions)")


if __name__ == "__main__":
    main()
