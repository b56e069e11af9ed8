"""The registration goes out before its own journal record is synced, never before the
points it is computed from are on disk: the background fsync, its failure, its bookkeeping."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

import kneenav.navigation.journal as jn
from kneenav.navigation import NavigationSession
from kneenav.navigation import demo as sim
from kneenav.navigation.igtl import NavigationServer


def test_a_change_appended_during_a_background_sync_is_synced_later(tmp_path, monkeypatch):
    j = jn.Journal(tmp_path / "s.json")
    j.compact({"revision": 0})
    calls = []
    real = jn.os.fdatasync
    monkeypatch.setattr(jn.os, "fdatasync", lambda fd: (calls.append(fd), real(fd)))
    j.append({"revision": 1})
    wait = j.sync_started()
    j.append({"revision": 2})  # while the fsync of revision 1 runs
    wait()
    assert len(calls) == 1
    j.sync()  # revision 2 is still pending: a second fsync
    assert len(calls) == 2
    j.sync()  # nothing pending: no fsync
    assert len(calls) == 2 and j.sync_started()() is None and len(calls) == 2
    j.close()


def test_register_sends_nothing_when_the_points_cannot_be_made_durable(tmp_path, monkeypatch):
    s = NavigationSession(sim.demo_atlas(), "right", tmp_path / "s.json")
    with s.batch():  # the points appended, not yet synced
        sim.simulate_digitization(s, sim.simulated_patient(5), np.random.default_rng(5))
        srv = NavigationServer(s)

        def eio(fd):
            raise OSError(5, "Input/output error")

        monkeypatch.setattr(jn.os, "fdatasync", eio)
        r = srv.handle(SimpleNamespace(message_type="STRING", device_name="Cmd",
                                       string="register"))
        monkeypatch.undo()
    assert [m.device_name for m in r] == ["KneenavError"], [m.device_name for m in r]
    assert "OSError" in r[0].string and "Input/output error" in r[0].string
    # the disk works again: the next register sends the registration and the scene
    r = srv.handle(SimpleNamespace(message_type="STRING", device_name="Cmd", string="register"))
    assert r[0].device_name == "AtlasToReference"
    s.close()
    again = NavigationSession.open(tmp_path / "s.json", sim.demo_atlas())
    assert again.n_points == s.n_points and again.registration is not None
    again.close()


class _Wire:
    """Stands in for the socket server: records what is sent, and whether the session's
    journal had changes not yet on disk at that moment."""

    def __init__(self, session):
        self.session, self.sent = session, []

    def send_message(self, m):
        j = self.session._journal
        self.sent.append((m.device_name, getattr(m, "string", ""), j._appended > j._synced))
        return True


def test_replies_keep_the_order_of_their_commands_with_a_session_file(tmp_path):
    s = NavigationSession(sim.demo_atlas(), "right", tmp_path / "s.json")
    sim.simulate_digitization(s, sim.simulated_patient(5), np.random.default_rng(5))
    srv = NavigationServer(s)
    wire = _Wire(s)
    srv._srv, srv._send_now = wire, wire.send_message  # serving, without sockets

    def cmd(text):
        return SimpleNamespace(message_type="STRING", device_name="Cmd", string=text)

    for text in ("status", "register", "status"):
        srv._inbox.put(cmd(text))
    srv._pass()  # one batch: the three commands are handled together
    assert srv._inbox.empty()
    names = [d for d, _, _ in wire.sent]
    assert names[:2] == ["KneenavStatus", "AtlasToReference"], names
    assert "ok status" in wire.sent[0][1] and "registration: none" in wire.sent[0][1]
    assert names[2:] == ["ResectionToReference", "AtlasModel", "DigitizedPoints",
                         "ResectionPlane", "MechanicalAxis", "APAxis", "KneenavQuality",
                         "KneenavStatus", "KneenavStatus"], names
    assert wire.sent[-2][1].startswith("ok register") and wire.sent[-1][1].startswith("ok status")
    assert "registration: none" not in wire.sent[-1][1]
    # the registration went out before its own journal record was synced; the rest after
    assert wire.sent[1][2] and not any(pending for _, _, pending in wire.sent[2:])
    s.close()
