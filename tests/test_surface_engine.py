"""The two exact closest-point engines agree, and the choice is explicit."""

from __future__ import annotations

import numpy as np
import pytest

from kneenav import Surface
from kneenav.errors import KneenavError
from kneenav.method.alignment import initial_alignment
from kneenav.navigation import demo as sim
from kneenav.registration import register
from kneenav.surface import closest_engine
from kneenav.transforms import apply

pytest.importorskip("numba", reason="comparing engines needs numba (pip install kneenav[fast])")


def _case():
    """Digitized points in the patient mesh's own coordinates and the landmark start."""
    atlas = sim.demo_atlas()
    patient = sim.simulated_patient(3)
    rng = np.random.default_rng(3)
    P = np.vstack(list(sim.digitize_regions(patient, sim.DEMO_REGIONS, 0.3, rng).values()))
    P = apply(np.linalg.inv(patient.mesh_to_reference), P)
    return atlas, P, initial_alignment(patient.landmarks, atlas.landmarks)


def test_libigl_and_numba_engines_give_the_same_registration(monkeypatch):
    atlas, P, init = _case()
    V, F = atlas.surface.vertices, atlas.surface.faces
    results = {}
    for engine in ("numba", "libigl"):
        monkeypatch.setenv("KNEENAV_CLOSEST", engine)
        S = Surface(V, F, name=engine)
        assert S.engine == engine
        results[engine] = register(P, S, init=init, model="affine")
    a, b = results["numba"], results["libigl"]
    assert abs(a.rms - b.rms) < 1e-4
    # exact engines: the same minimum; rounding may flip the last accept/stop decision
    dT = np.linalg.inv(a.transform) @ b.transform
    knee = atlas.landmarks.knee_center
    assert np.linalg.norm(dT[:3, :3] @ knee + dT[:3, 3] - knee) < 0.01


def test_engine_choice_errors(monkeypatch):
    monkeypatch.setenv("KNEENAV_CLOSEST", "kdtree")
    with pytest.raises(KneenavError, match="use one of numba, libigl"):
        closest_engine()
    monkeypatch.setenv("KNEENAV_CLOSEST", "libigl")
    assert closest_engine() == "libigl"
    monkeypatch.delenv("KNEENAV_CLOSEST")
    assert closest_engine() == "numba"  # installed here
