"""What 3D Slicer is sent after a registration: the atlas model, the digitized points with
their residuals, the resection plane and the axes, as POLYDATA in the reference frame,
never for a rejected registration; POLYDATA bytes as the OpenIGTLink library lays them out."""

from __future__ import annotations

import struct
from types import SimpleNamespace

import numpy as np
import pyigtl
import pytest

from kneenav.navigation import NavigationSession
from kneenav.navigation import demo as sim
from kneenav.navigation.display import session_scene
from kneenav.navigation.igtl import SCENE_DEVICES, NavigationServer
from kneenav.navigation.polydata import PolyDataMessage, cells, triangles
from kneenav.transforms import apply


def _session(regions, seed=5):
    s = NavigationSession(sim.demo_atlas(), "right")
    sim.simulate_digitization(s, sim.simulated_patient(seed), np.random.default_rng(seed),
                              regions)
    return s


def _roundtrip(msg):
    data = msg.pack()
    f = pyigtl.MessageBase.parse_header(data[:58])
    out = pyigtl.MessageBase.create_message(f["message_type"])
    out.unpack(f, data[58:])
    return out


@pytest.fixture(scope="module")
def accepted():
    srv = NavigationServer(_session(sim.DEMO_REGIONS))
    replies = srv.handle(SimpleNamespace(message_type="STRING", device_name="Cmd",
                                         string="register"))
    return srv.session, {m.device_name: _roundtrip(m) for m in replies}


def test_accepted_registration_sends_the_scene_in_the_reference_frame(accepted):
    session, got = accepted
    assert set(SCENE_DEVICES) <= set(got)
    T = session.atlas_to_patient()
    atlas = session.atlas
    model = got["AtlasModel"]
    assert isinstance(model, PolyDataMessage)
    assert np.allclose(model.points, apply(T, atlas.surface.vertices), atol=1e-3)  # float32
    assert np.array_equal(model.polygons.reshape(-1, 4)[:, 1:], atlas.surface.faces)
    pts = got["DigitizedPoints"]
    P = session.points()
    assert np.allclose(pts.points, P, atol=1e-3)
    assert np.array_equal(pts.vertices.reshape(-1, 2)[:, 1], np.arange(len(P)))
    r = pts.attributes["residual_mm"]
    d = atlas.surface.closest(session.registration.apply(P)).distances
    assert np.allclose(np.abs(r), d, atol=1e-4)
    assert (r > 0).any() and (r < 0).any()  # signed: points inside and outside
    assert np.sqrt(np.mean(r**2)) == pytest.approx(session.registration.rms, rel=0.05)
    # the plane square lies on the plane of ResectionToReference, the axes where the plan is
    M = got["ResectionToReference"].matrix
    sq = got["ResectionPlane"].points
    assert np.abs((sq - M[:3, 3]) @ M[:3, 2]).max() < 1e-3
    assert np.allclose(np.linalg.norm(sq - sq.mean(0), axis=1), 40 * np.sqrt(2), atol=1e-3)
    plan = session.transfer()
    mech = got["MechanicalAxis"]
    assert np.allclose(mech.points, [plan["knee_center"].point, plan["hip_center"].point],
                       atol=1e-3)
    assert list(mech.lines) == [2, 0, 1]
    ap = got["APAxis"].points
    u = (ap[1] - ap[0]) / np.linalg.norm(ap[1] - ap[0])
    assert abs(u @ plan["ap_axis"].direction) > 1 - 1e-6


def test_the_scene_of_a_mirrored_patient_keeps_the_atlas_normals_outward():
    s = NavigationSession(sim.demo_atlas(), "left")
    patient = sim.simulated_patient(3)
    from kneenav.anatomy.mirror import mirror

    surf, lm, _ = mirror(patient.surface, patient.landmarks)
    left = sim.SimulatedPatient(surf, lm, patient.mesh_to_reference)
    sim.simulate_digitization(s, left, np.random.default_rng(3))
    s.register()
    assert s.quality().accepted
    sc = session_scene(s)
    assert np.linalg.det(sc.atlas_to_patient[:3, :3]) < 0
    def volume(V, F):  # signed: > 0 when the normals point outward
        return np.linalg.det(V[F]).sum() / 6

    atlas = s.atlas.surface
    assert volume(atlas.vertices, atlas.faces) > 0
    assert volume(sc.atlas_vertices, sc.atlas_faces) > 0  # flipped winding: still outward
    assert volume(sc.atlas_vertices, atlas.faces) < 0  # (unflipped it would point inward)


def test_a_rejected_registration_sends_no_scene():
    regions = dict(sim.DEMO_REGIONS)
    del regions["posterior_lateral_condyle"]
    srv = NavigationServer(_session(regions))
    r = srv.handle(SimpleNamespace(message_type="STRING", device_name="Cmd", string="register"))
    assert [m.device_name for m in r] == ["KneenavQuality", "KneenavError"]
    assert not [m for m in r if m.message_type in ("POLYDATA", "TRANSFORM")]


def test_polydata_bytes_follow_the_openigtlink_layout():
    m = PolyDataMessage([[1, 2, 3], [4, 5, 6], [7, 8, 9]], vertices=cells([[0], [2]]),
                        lines=cells([[0, 1, 2]]), polygons=triangles([[0, 1, 2]]),
                        attributes={"residual_mm": [0.5, -1.0, 2.0]}, device_name="X")
    body = m.pack()[58:]
    head = struct.unpack_from("> 10I", body)
    assert head == (3, 2, 16, 1, 16, 1, 16, 0, 0, 1)
    pos = 40
    assert np.array_equal(np.frombuffer(body, ">f4", 9, pos), np.arange(1, 10))
    pos += 36
    assert list(np.frombuffer(body, ">u4", 12, pos)) == [1, 0, 1, 2, 3, 0, 1, 2, 3, 0, 1, 2]
    pos += 48
    assert struct.unpack_from("> B B I", body, pos) == (0, 1, 3)  # point scalars, 1 value
    pos += 6
    assert body[pos:pos + 12] == b"residual_mm\0"  # 12 bytes: even, no padding
    pos += 12
    assert list(np.frombuffer(body, ">f4", 3, pos)) == [0.5, -1.0, 2.0]
    assert len(body) == pos + 12
    # an odd total of name bytes is padded to even, and the decoder skips the pad
    m.attributes = {"ab": [1.0, 2.0, 3.0], "rgb": np.eye(3)}
    back = _roundtrip(m)
    assert np.allclose(back.attributes["ab"], [1, 2, 3]) and np.allclose(back.attributes["rgb"],
                                                                           np.eye(3))
    assert np.array_equal(back.lines, [3, 0, 1, 2]) and np.array_equal(back.vertices,
                                                                        [1, 0, 1, 2])
    with pytest.raises(ValueError, match="1-4 values per point"):
        PolyDataMessage([[0, 0, 0]], attributes={"bad": [1.0, 2.0]}).pack()


def test_a_pyigtl_client_receives_the_scene_over_the_wire(tmp_path):
    s = _session(sim.DEMO_REGIONS, seed=7)
    srv = NavigationServer(s, port=0).start()
    c = sim._Client(srv.port)
    try:
        got = c.command("register", until=("KneenavStatus", "KneenavError"), timeout=60)
        names = [m.device_name for m in got]
        assert names[0] == "AtlasToReference" and set(SCENE_DEVICES) <= set(names), names
        model = next(m for m in got if m.device_name == "AtlasModel")
        assert len(model.points) == len(s.atlas.surface.vertices)
        c.send([pyigtl.StringMessage("status", device_name="Cmd")])  # the client lives on
        assert "ok status" in c.wait(("KneenavStatus",))[-1].string
    finally:
        c.close()
        srv.stop()
