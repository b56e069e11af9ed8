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
