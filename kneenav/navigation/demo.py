"""A simulated navigated surgery: the MC22 right femur placed in a random tracker pose,
pivoting, landmark and surface digitization with noise, all streamed to the OpenIGTLink
server over loopback. The simulation helpers are reused by the tests and the benchmark.
"""

from __future__ import annotations

import json
import socket
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..anatomy.regions import digitization_points
from ..atlas import DEFAULT_ATLAS_MESH, DEMO_PATIENT_MESH, Atlas, data_path
from ..errors import KneenavError
from ..registration import horn
from ..surface import Surface
from ..transforms import apply, from_rotation_translation
from .session import DIGITIZED_LANDMARKS

__all__ = [
    "simulate_digitization",
    "SimulatedPatient",
    "simulated_patient",
    "demo_atlas",
    "digitize_landmarks",
    "digitize_regions",
    "circumduction_poses",
    "run_navigation_demo",
    "DEMO_REGIONS",
]

#: regions and point counts the demo digitizes (1,000 points in all)
DEMO_REGIONS = {
    "anterior": 250,
    "patellar_groove": 100,
    "medial": 150,
    "lateral": 150,
    "posterior_medial_condyle": 100,
    "posterior_lateral_condyle": 100,
    "distal_medial_condyle": 75,
    "distal_lateral_condyle": 75,
}

_CACHE: dict = {}


def _detect(surface: Surface):
    from ..anatomy.detection import detect_landmarks

    return detect_landmarks(surface)


def demo_atlas() -> Atlas:
    """The default atlas with landmarks (detected when the shipped landmark file is absent)."""
    if "atlas" not in _CACHE:
        from ..atlas import load_default_atlas

        a = load_default_atlas()
        if a.landmarks is None:
            a = Atlas(a.surface, _detect(a.surface), a.name)
        _CACHE["atlas"] = a
    return _CACHE["atlas"]


@dataclass(frozen=True, eq=False)
class SimulatedPatient:
    """The patient femur: its mesh and landmarks in mesh coordinates, and the rigid pose
    ``mesh_to_reference`` of the femur in the reference-marker frame."""

    surface: Surface
    landmarks: object
    mesh_to_reference: np.ndarray

    def to_reference(self, points) -> np.ndarray:
        return apply(self.mesh_to_reference, points)


def simulated_patient(seed: int = 0) -> SimulatedPatient:
    """MC22's right femur (detected landmarks) in a random pose in the reference frame."""
    if "patient" not in _CACHE:
        s = Surface.load(data_path(DEMO_PATIENT_MESH), name="MC22_femur_r (simulated patient)")
        _CACHE["patient"] = (s, _detect(s))
    s, lm = _CACHE["patient"]
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=rng).as_matrix()
    # The reference marker sits on the distal femur: put the knee ~100 mm from its origin.
    t = -R @ lm.knee_center + rng.uniform(-100, 100, 3)
    return SimulatedPatient(s, lm, from_rotation_translation(R, t))


def digitize_landmarks(patient: SimulatedPatient, noise_mm: float = 1.0, rng=None) -> dict:
    """Stylus touches of the digitized landmarks (reference frame), with isotropic noise."""
    rng = np.random.default_rng(0) if rng is None else rng
    return {
        n: patient.to_reference(getattr(patient.landmarks, n)[None])[0] + rng.normal(0, noise_mm, 3)
        for n in DIGITIZED_LANDMARKS
    }


def digitize_regions(
    patient: SimulatedPatient, regions: dict | None = None, noise_mm: float = 0.3, rng=None
) -> dict:
    """Simulated stylus points per region (reference frame): ``regions`` maps a
    :mod:`kneenav.anatomy.regions` name -> point count, sampled area-uniformly on that
    region of the patient mesh with isotropic ``noise_mm`` noise."""
    rng = np.random.default_rng(0) if rng is None else rng
    regions = DEMO_REGIONS if regions is None else regions
    out = {}
    for name, n in regions.items():
        P = digitization_points(patient.surface, patient.landmarks, regions=[name], n=n,
                                noise_mm=noise_mm, rng=rng)
        out[name] = patient.to_reference(P)
    return out


def simulate_digitization(session, patient: SimulatedPatient, rng, regions: dict | None = None,
                          landmark_noise_mm: float = 1.0, point_noise_mm: float = 0.3,
                          pivot_poses: int = 200) -> None:
    """Fill a session as a surgeon would: pivoting (25 deg cone, 0.3 mm marker noise), the
    digitized landmarks, then stylus points per region (see :func:`digitize_regions`)."""
    hip = patient.to_reference(patient.landmarks.hip_center[None])[0]
    session.hip_center_from_pivoting(circumduction_poses(hip, pivot_poses, 25.0, 0.3, rng))
    for n, p in digitize_landmarks(patient, landmark_noise_mm, rng).items():
        session.add_landmark(n, p)
    for r, P in digitize_regions(patient, regions, point_noise_mm, rng).items():
        session.add_points(r, P)


_FIDUCIALS = np.array([[0.0, 0.0, 0.0], [50.0, 0.0, 0.0], [0.0, 40.0, 0.0], [0.0, 0.0, 30.0]])


def circumduction_poses(
    hip_reference, n: int = 200, cone_deg: float = 25.0, noise_mm: float = 0.3, rng=None,
    single_axis: bool = False,
) -> np.ndarray:
    """Femur-marker poses (marker -> camera) while the leg circles about the hip centre.

    ``noise_mm`` is the tracking noise on each of four marker fiducials (50 x 40 x 30 mm
    marker), the pose refitted from them as a tracker does. ``single_axis`` gives pure
    flexion (a degenerate pivot).
    """
    rng = np.random.default_rng(0) if rng is None else rng
    h = np.asarray(hip_reference, dtype=float)
    base = Rotation.random(random_state=rng).as_matrix()
    hip_cam = np.array([50.0, -100.0, -1500.0])
    out = np.empty((n, 4, 4))
    for k in range(n):
        phi = 4 * np.pi * k / n
        a = np.radians(cone_deg) * (0.5 + 0.5 * k / n)
        rv = a * (np.array([np.sin(phi), 0, 0]) if single_axis else
                  np.array([np.cos(phi), np.sin(phi), 0.0]))
        R = Rotation.from_rotvec(rv).as_matrix() @ base
        T = from_rotation_translation(R, hip_cam - R @ h)
        if noise_mm > 0:
            X = apply(T, _FIDUCIALS) + rng.normal(0, noise_mm, _FIDUCIALS.shape)
            T = horn(_FIDUCIALS, X)
        out[k] = T
    return out


# ---------------------------------------------------------------------- the demo
class _Client:
    """A pyigtl client that keeps every reply and sends in queue-sized batches."""

    def __init__(self, port: int):
        import pyigtl

        from .igtl import attach_inbox

        self.pyigtl = pyigtl
        self.c = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)
        self.inbox = attach_inbox(self.c)
        t0 = time.time()
        while not self.c.is_connected():
            if time.time() - t0 > 10:
                raise KneenavError(f"could not connect to the navigation server on port {port}")
            time.sleep(0.01)

    def send(self, msgs, batch: int = 50) -> None:
        for i, m in enumerate(msgs):
            self.c.send_message(m, wait=(i % batch == batch - 1) or i == len(msgs) - 1)

    def command(self, text: str, *, until=("KneenavStatus", "KneenavError"), timeout=30.0):
        """Send a STRING command; return every reply up to its status or error STRING."""
        self.send([self.pyigtl.StringMessage(text, device_name="KneenavCommand")])
        return self.wait(until, timeout)

    def wait(self, until, timeout=30.0) -> list:
        got, t0 = [], time.time()
        while time.time() - t0 < timeout:
            try:
                m = self.inbox.get(timeout=0.05)
            except Exception:
                continue
            got.append(m)
            if m.device_name in until:
                return got
        raise KneenavError(f"no reply from the navigation server within {timeout:.0f} s")

    def stylus(self, points) -> None:
        msgs = []
        for p in np.asarray(points, dtype=float):
            M = np.eye(4)
            M[:3, 3] = p
            msgs.append(self.pyigtl.TransformMessage(M, device_name="StylusTipToReference"))
        self.send(msgs)

    def close(self) -> None:
        self.c.stop()


def _last_string(replies) -> str:
    s = [m.string for m in replies
         if m.message_type == "STRING" and m.device_name != "KneenavQuality"]
    return s[-1] if s else "(no reply)"


class _SimulatedPlus:
    """pyigtl's server playing PlusServer: streams the tools' TRANSFORMs to kneenav's tracker
    link, and returns once the link has fed each burst to the navigation server."""

    def __init__(self):
        import signal

        import pyigtl

        self.pyigtl = pyigtl
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        saved = {g: signal.getsignal(g) for g in (signal.SIGINT, signal.SIGTERM)}
        self.srv = pyigtl.OpenIGTLinkServer(port=self.port, local_server=True)
        for g, h in saved.items():  # pyigtl installs its own handlers; keep the caller's
            signal.signal(g, h)
        self.link = None
        self.sent = 0

    def stream(self, device: str, matrices, batch: int = 50) -> None:
        t0 = time.monotonic()
        while not self.srv.is_connected():
            if time.monotonic() - t0 > 10:
                raise KneenavError("kneenav's tracker link never connected to the simulated PLUS")
            time.sleep(0.005)
        matrices = list(matrices)
        for i, M in enumerate(matrices):
            self.srv.send_message(self.pyigtl.TransformMessage(M, device_name=device),
                                  wait=i % batch == batch - 1 or i == len(matrices) - 1)
        self.sent += len(matrices)
        if not self.link.wait_for(lambda st: st.transforms == self.sent, timeout=30):
            raise KneenavError(f"the tracker link took {self.link.status().transforms} of "
                               f"{self.sent} streamed transforms")

    def tips(self, points) -> None:
        from .igtl import STYLUS

        self.stream(STYLUS, [from_rotation_translation(np.eye(3), p)
                                 for p in np.asarray(points, dtype=float)])

    def stop(self) -> None:
        self.srv.stop()


def run_navigation_demo(port: int | None = None, seed: int = 0, out=print, *, plot=None,
                        export="kneenav-demo-slicer", points: int | None = None,
                        noise_mm: float = 0.3) -> int:
    """Run a whole simulated surgery as in the OR: a simulated PlusServer streams the stylus
    and femur-marker poses to kneenav's tracker link (:class:`~kneenav.navigation.tracker.
    TrackerClient`), a pyigtl client plays 3D Slicer (commands, and receives the scene).
    Prints each step; with ``plot`` draws the residual picture; writes the 3D Slicer folder
    (:func:`kneenav.navigation.slicer_files.write_slicer_folder`) of an accepted
    registration to ``export`` (None: no folder). ``points``: surface points in all
    (default 1000, split over the regions as :data:`DEMO_REGIONS`); ``noise_mm``: stylus
    noise SD. Returns 0 when accepted, else 1."""
    from .igtl import FEMUR_MARKER, NavigationServer
    from .session import NavigationSession
    from .tracker import TrackerClient

    total = sum(DEMO_REGIONS.values())
    points = total if points is None else int(points)
    if points < len(DEMO_REGIONS):
        raise KneenavError(f"the navigation demo needs at least {len(DEMO_REGIONS)} points "
                           f"(one per region), got {points}")
    if not np.isfinite(noise_mm) or noise_mm < 0:
        raise KneenavError(f"stylus noise must be a finite SD >= 0 mm, got {noise_mm}")
    if export is not None and Path(export).exists() and not Path(export).is_dir():
        raise KneenavError(f"--export {export} is a file; name a folder for the Slicer files")
    regions = {r: max(1, round(k * points / total)) for r, k in DEMO_REGIONS.items()}
    rng = np.random.default_rng(seed)
    out("kneenav navigation demo: simulated patient MC22_femur_r, atlas "
        f"{DEFAULT_ATLAS_MESH.split('.')[0]}")
    atlas = demo_atlas()
    patient = simulated_patient(seed)
    with tempfile.TemporaryDirectory() as tmp:
        session = NavigationSession(atlas, patient.landmarks.side, Path(tmp) / "session.json")
        server = NavigationServer(session, port=0 if port is None else port).start()
        plus = _SimulatedPlus()
        link = client = None
        try:
            link = TrackerClient(server, "127.0.0.1", plus.port, min_backoff_s=0.02,
                                 max_backoff_s=0.5).start()
            plus.link = link
            out(f"server listening on 127.0.0.1:{server.port}; tracker link to the simulated "
                f"PlusServer on 127.0.0.1:{plus.port}; session file {session.path}")
            client = _Client(server.port)
            # 1. kinematic hip centre: PLUS streams the femur marker while the leg circles
            hip_ref = patient.to_reference(patient.landmarks.hip_center[None])[0]
            out(_last_string(client.command("pivot start")))
            plus.stream(FEMUR_MARKER, circumduction_poses(hip_ref, 300, 25.0, 0.3, rng))
            out(_last_string(client.command("pivot stop")))
            err = np.linalg.norm(session.landmarks["hip_center"] - hip_ref)
            out(f"  hip centre error {err:.2f} mm (simulation truth)")
            # 2. landmarks: the stylus rests on each (PLUS), Slicer names it
            for name, p in digitize_landmarks(patient, 1.0, rng).items():
                plus.tips([p])
                out(_last_string(client.command(f"landmark {name}")))
            # 3. surface points streamed by PLUS while Slicer says which region
            pts = digitize_regions(patient, regions, noise_mm, rng)
            for region, P in pts.items():
                client.command(f"collect {region}")
                plus.tips(P)
                out(f"collect {region}: PLUS streamed {len(P)} stylus tips")
            client.command("collect stop")
            # 4. registration
            t0 = time.perf_counter()
            replies = client.command("register")
            dt = time.perf_counter() - t0
            out(_last_string(replies))
            T = [m.matrix for m in replies if m.device_name == "AtlasToReference"]
            ok = False
            if T:
                allp = np.vstack(list(pts.values()))
                Tinv = np.linalg.inv(np.asarray(T[-1], dtype=float))
                d = atlas.surface.closest(apply(Tinv, allp)).distances
                rms = float(np.sqrt(np.mean(d**2)))
                out(f"  AtlasToReference received {1000 * dt:.0f} ms after 'register'; "
                    f"registered points lie {rms:.2f} mm RMS from the atlas surface")
                q = [json.loads(m.string) for m in replies if m.device_name == "KneenavQuality"]
                ok = bool(q and q[-1]["accepted"])
            # 5. verification and the plan
            plus.tips(patient.to_reference(patient.landmarks.lateral_epicondyle[None]))
            out(_last_string(client.command("verify")) + " (touching the lateral epicondyle)")
            if ok:
                plane = session.transfer()["distal_resection"]
                out(f"distal resection plane in the reference frame: point "
                    f"{np.round(plane.point, 1)}, normal {np.round(plane.normal, 3)} (sent as "
                    "ResectionToReference)")
                out(_last_string(client.command("status")))
                _pictures_and_files(session, plot, export, out)
            else:
                out("registration rejected: no AtlasToReference / ResectionToReference sent")
            out(_last_string(client.command("save")))
            out("demo " + ("succeeded" if ok else "FAILED"))
            return 0 if ok else 1
        finally:
            if client is not None:
                client.close()
            if link is not None:
                link.stop()
            plus.stop()
            server.stop()


def _pictures_and_files(session, plot, export, out) -> None:
    """The residual picture and the Slicer folder of the session's accepted registration."""
    if plot:
        from .residual_plot import plot_residuals

        plot_residuals(session.points(), session.registration.transform, session.atlas, plot,
                       labels=session._labels(), title="kneenav navigation demo")
        out(f"wrote {plot} (points coloured by residual, per-region residuals)")
    if export:
        from .display import session_scene
        from .slicer_files import write_slicer_folder

        files = write_slicer_folder(session_scene(session), export,
                                    session.atlas.require_landmarks())
        out(f"wrote the 3D Slicer folder {export}: " + ", ".join(f.name for f in files))
