"""Property-based: landmark detection on things that are not (quite) femurs.

Spheres, boxes, cylinders, random blobs, a femur scaled 0.1x / 10x, cut in half or
stretched and sheared: every outcome is a KneenavError or landmarks that pass the
plausibility checks. Uses the embedded default atlas bone (no shared data needed).
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import trimesh

hypothesis = pytest.importorskip("hypothesis")
from fuzz_outcomes import outcome  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from kneenav.anatomy import detect_landmarks  # noqa: E402
from kneenav.anatomy.landmarks import FemurLandmarks  # noqa: E402
from kneenav.anatomy.plausibility import check_plausible  # noqa: E402
from kneenav.atlas import load_default_atlas  # noqa: E402
from kneenav.surface import Surface  # noqa: E402

#: detection takes ~1 s on a whole femur: a fiftieth of the profile's examples (>= 4)
_FEW = max(4, settings.default.max_examples // 50)


@functools.lru_cache(maxsize=1)
def _femur():
    a = load_default_atlas()
    return a.surface, a.landmarks


def _checked(surface: Surface):
    def check(lm):
        assert isinstance(lm, FemurLandmarks)
        check_plausible(lm, surface.name, surface.vertices)
        assert lm.geometric_side() == lm.side
        assert surface.closest(lm.knee_center[None]).distances[0] < 0.01
    return check


def _detect(test: str, surface: Surface):
    return outcome(test, lambda: detect_landmarks(surface), _checked(surface))


def _flatten_beyond(s: Surface, lm, fraction: float, keep_distal: bool) -> Surface:
    z = lm.mechanical_axis if keep_distal else -lm.mechanical_axis
    start = lm.knee_center if keep_distal else lm.hip_center
    origin = start + fraction * np.linalg.norm(lm.hip_center - lm.knee_center) * z
    V = s.vertices.copy()
    h = (V - origin) @ z
    V[h > 0] -= np.outer(h[h > 0], z)
    return Surface(V, s.faces, name=f"femur cut at {fraction:.2f}", drop_degenerate=True)


def _shapes():
    s, lm = _femur()
    return {
        "sphere r30": lambda: Surface.from_mesh(trimesh.creation.icosphere(3, 30.0)),
        "sphere r250": lambda: Surface.from_mesh(trimesh.creation.icosphere(3, 250.0)),
        "box 40x50x400": lambda: Surface.from_mesh(trimesh.creation.box([40, 50, 400])),
        "cylinder r15 l420": lambda: Surface.from_mesh(
            trimesh.creation.cylinder(15.0, 420.0, sections=48)),
        "capsule r25 l380": lambda: Surface.from_mesh(
            trimesh.creation.capsule(380.0, 25.0, count=[24, 24])),
        "femur x0.1": lambda: Surface(0.1 * s.vertices, s.faces, name="femur x0.1"),
        "femur x10": lambda: Surface(10.0 * s.vertices, s.faces, name="femur x10"),
        "femur x0.7": lambda: Surface(0.7 * s.vertices, s.faces, name="femur x0.7"),
        "distal half": lambda: _flatten_beyond(s, lm, 0.5, keep_distal=True),
        "proximal half": lambda: _flatten_beyond(s, lm, 0.5, keep_distal=False),
    }


@pytest.mark.parametrize("shape", sorted(_shapes()))
def test_detection_on_non_femurs(shape):
    _detect(f"detect({shape})", _shapes()[shape]())


@st.composite
def _blob(draw):
    """An elongated random blob: an icosphere stretched to a bone's length, with smooth
    random bumps (low-order spherical-harmonic-like terms) of up to 30 % of its radius."""
    m = trimesh.creation.icosphere(3, 1.0)
    V = np.asarray(m.vertices)
    length = draw(st.floats(260.0, 520.0))
    radius = draw(st.floats(10.0, 60.0))
    c = draw(st.lists(st.floats(-0.3, 0.3), min_size=6, max_size=6))
    x, y, z = V.T
    bump = 1 + c[0] * x * y + c[1] * z * z + c[2] * x + c[3] * np.sin(3 * z) + c[4] * y * z \
        + c[5] * np.cos(5 * x)
    W = V * bump[:, None]
    W[:, 2] *= length / 2.0
    W[:, :2] *= radius
    return Surface(W, m.faces, name="random blob")


@settings(max_examples=_FEW)
@given(_blob())
def test_detection_on_random_blobs(blob):
    _detect("detect(random blob)", blob)


@settings(max_examples=_FEW)
@given(st.lists(st.floats(-0.25, 0.25), min_size=9, max_size=9),
       st.floats(0.0, 0.3), st.integers(0, 2**31 - 1))
def test_detection_on_stretched_sheared_noisy_femurs(A, noise, seed):
    s, _lm = _femur()
    M = np.eye(3) + np.reshape(A, (3, 3))
    if np.linalg.det(M) < 0.2:
        M = np.eye(3) + 0.5 * np.reshape(A, (3, 3))
    rng = np.random.default_rng(seed)
    V = (s.vertices - s.vertices.mean(axis=0)) @ M.T
    V = V + rng.normal(scale=noise, size=V.shape)
    F = s.faces if np.linalg.det(M) > 0 else s.faces[:, ::-1]
    surface = Surface(V, F, name="deformed femur", drop_degenerate=True)
    _detect("detect(stretched/sheared/noisy femur)", surface)
