"""Shared fixtures: the real femur meshes in ../shared/data/femurs and samples on them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kneenav import Surface

FEMURS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "femurs"


def study_module(script: str, name: str):
    """A script of ``studies/`` (``script``: its file name) imported as module ``name``."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "studies" / script
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def femur_path(name: str) -> Path:
    p = FEMURS / name
    if not p.exists():
        pytest.skip(f"shared femur mesh {p} not available")
    return p


@pytest.fixture(scope="session")
def femur_dir() -> Path:
    return FEMURS


@pytest.fixture(scope="session")
def atlas_surface() -> Surface:
    return Surface.load(femur_path("LHDL_CT_femur_r.ply"))


@pytest.fixture(scope="session")
def distal_faces(atlas_surface) -> np.ndarray:
    """Faces of the LHDL femur's distal 60 mm (its knee lies at the low-z end of the scan)."""
    V = atlas_surface.vertices
    distal = V[:, 2] < V[:, 2].min() + 60.0
    return distal[atlas_surface.faces].all(axis=1)


@pytest.fixture(scope="session")
def distal_points(atlas_surface, distal_faces) -> np.ndarray:
    return atlas_surface.sample(600, np.random.default_rng(1234), distal_faces)


# --------------------------------------------------------------------------- hypothesis
# Profiles for the property-based suites (tests/test_fuzz_*.py): "ci" (default, fixed
# derandomised examples, fast) and "long" (>= 10,000 cases per test, random):
#   python -m pytest tests/test_fuzz_readers.py --hypothesis-profile=long
try:
    import os as _os

    from hypothesis import HealthCheck as _HealthCheck
    from hypothesis import settings as _hsettings

    _slow = [_HealthCheck.too_slow, _HealthCheck.data_too_large, _HealthCheck.filter_too_much]
    _hsettings.register_profile("ci", max_examples=40, derandomize=True, deadline=None,
                                suppress_health_check=_slow, print_blob=True)
    _hsettings.register_profile("long", max_examples=10000, deadline=None,
                                suppress_health_check=_slow, print_blob=True)
    _hsettings.load_profile(_os.environ.get("HYPOTHESIS_PROFILE", "ci"))
except ImportError:  # hypothesis is a test dependency; without it the fuzz suites skip
    pass
