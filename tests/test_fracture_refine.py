"""The chosen fits refined on the whole bone surface: the answer no longer moves with the
draw of surface samples (it moved by up to 0.64 mm / 0.31 deg against another person's
atlas before), and the oracle stays exact."""

import numpy as np
import pytest
import trimesh
from conftest import femur_path

from kneenav import Surface
from kneenav.anatomy.detection import detect_landmarks
from kneenav.errors import KneenavError
from kneenav.fracture.align import face_samples
from kneenav.fracture.decompose import DOF
from kneenav.fracture.malalignment import malalignment
from kneenav.fracture.simulate import simulate_fracture


@pytest.fixture(scope="module")
def case():
    s = Surface.load(femur_path("MC22_femur_r.ply"))
    lm = detect_landmarks(s)
    return simulate_fracture(s, lm, np.random.default_rng(0), gap_mm=20.0,
                             comminution_pieces=1)


def test_another_draw_of_samples_gives_the_same_answer(case):
    """MC22 right against the default (LHDL) atlas: two draws, one answer (0.05 mm/deg)."""
    runs = [malalignment(case.proximal, case.distal, list(case.comminution), "right",
                         rng=np.random.default_rng(seed)) for seed in (0, 1)]
    a, b = (r.as_dict() for r in runs)
    for k in (*DOF, "leg_length_mm"):
        assert abs(a[k] - b[k]) <= 0.05, (k, a[k], b[k])
    assert all(r.accepted and r.fits_converged for r in runs)
    assert all(r.timings["refine_s"] > 0 for r in runs)


def test_face_samples_are_the_face_centres_weighted_by_area():
    box = trimesh.creation.box((10.0, 20.0, 40.0)).subdivide().subdivide()
    X, w = face_samples(box)
    assert len(X) == len(box.faces) and abs(w.sum() - box.area) < 1e-9
    np.testing.assert_allclose(w @ X / w.sum(), box.center_mass, atol=1e-9)
    top = box.triangles_center[:, 2] > 19.0
    X, w = face_samples(box, top)
    assert np.allclose(X[:, 2], 20.0) and abs(w.sum() - 200.0) < 1e-9
    with pytest.raises(KneenavError, match="no bone surface"):
        face_samples(box, np.zeros(len(box.faces), bool))


def test_a_failed_refit_rejects_with_its_own_reason(case, monkeypatch):
    """Regression (review): a refit that raised was reported as 'a registration stopped at
    its iteration cap'; it now says what failed, and every DOF is unmeasured."""
    import kneenav.fracture.malalignment as mal

    def fails(*args, **kwargs):
        raise KneenavError("scales [0.7, 1.0, 1.0] outside (0.8, 1.25)")

    monkeypatch.setattr(mal, "refine", fails)
    r = malalignment(case.proximal, case.distal, list(case.comminution), "right")
    assert not r.accepted and not r.fits_converged
    assert set(r.unreliable) == set(DOF) | {"leg_length_mm"}
    assert any("refit on the whole bone surface failed (scales" in w for w in r.reasons)
    assert not any("iteration cap" in w for w in r.reasons)
    assert "scales" in r.timings["refine_failed"]
