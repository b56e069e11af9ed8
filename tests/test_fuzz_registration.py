"""Fuzzing the registration API (issue 9): every outcome is a KneenavError or a result that
passes the result checks (finite, a proper rotation for rigid, correspondences > 0, scales in
range for affine). Profiles: tests/conftest.py (``--hypothesis-profile=long`` for 10,000+)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from kneenav import KneenavError, Surface
from kneenav import transforms as tf
from kneenav.registration import AFFINE_SCALE_RANGE, affine_icp, register, rigid_icp
from kneenav.registration.result import RegistrationResult

SURFACE = Surface.from_mesh(trimesh.creation.icosphere(subdivisions=3, radius=40.0),
                            name="sphere r40")
BOX = Surface.from_mesh(trimesh.creation.box(extents=(80.0, 50.0, 30.0)), name="box")

floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
finite = st.floats(-200, 200, allow_nan=False, allow_infinity=False)
points = st.one_of(
    arrays(np.float64, st.tuples(st.integers(0, 60), st.just(3)), elements=finite),
    arrays(np.float64, st.tuples(st.integers(0, 8), st.integers(1, 5)), elements=floats),
    st.lists(st.lists(finite, min_size=2, max_size=4), max_size=6),
    st.just("points"), st.none(), st.just({"x": 1}),
)
option_values = st.one_of(st.none(), st.integers(-3, 300), floats, st.text(max_size=4),
                          st.booleans(), st.just([1]))
options = st.fixed_dictionaries({}, optional={
    "max_iterations": option_values, "tolerance": option_values,
    "trim_fraction": option_values, "max_distance_mm": option_values,
    "accelerate": st.sampled_from(["plane", "besl-mckay", None, "fast", 3]),
})
starts = st.one_of(
    st.none(),
    st.builds(lambda r, t, s: tf.perturbation(np.random.default_rng(r), np.zeros(3), t, s),
              st.integers(0, 10**6), st.floats(0, 180), st.floats(0, 100)),
    arrays(np.float64, st.sampled_from([(4, 4), (3, 3), (4,)]), elements=floats),
)


def _check_result(r: RegistrationResult, model: str) -> None:
    assert np.isfinite(r.transform).all() and np.isfinite(r.rms) and r.rms >= 0
    assert r.n_correspondences > 0 and r.n_points >= r.n_correspondences
    assert all(b <= a + 1e-9 for a, b in zip(r.rms_history, r.rms_history[1:], strict=False))
    if model == "rigid":
        assert tf.is_rigid(r.update, tol=1e-6)
    else:
        sv = tf.linear_singular_values(r.update)
        assert AFFINE_SCALE_RANGE[0] <= sv[-1] and sv[0] <= AFFINE_SCALE_RANGE[1]
        assert np.linalg.det(r.update[:3, :3]) > 0


@settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(P=points, init=starts, opts=options, model=st.sampled_from(["rigid", "affine"]),
       surface=st.sampled_from([SURFACE, BOX]))
def test_register_outcome_is_an_error_or_a_checked_result(P, init, opts, model, surface):
    try:
        r = register(P, surface, init, model=model, **opts)
    except KneenavError:
        return
    _check_result(r, model)
    if r.rigid_stage is not None:
        _check_result(r.rigid_stage, "rigid")


@settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10**6), n=st.integers(3, 80), rot=st.floats(0, 60),
       shift=st.floats(0, 30), noise=st.floats(0, 2),
       icp=st.sampled_from([rigid_icp, affine_icp]))
def test_icp_on_surface_samples_always_passes_the_checks(seed, n, rot, shift, noise, icp):
    rng = np.random.default_rng(seed)
    P = BOX.sample(n, rng) + rng.normal(scale=noise, size=(n, 3))
    init = tf.perturbation(rng, np.zeros(3), rot, shift)
    try:
        r = icp(P, BOX, init)
    except KneenavError:
        return
    _check_result(r, "rigid" if icp is rigid_icp else "affine")


@pytest.mark.parametrize("opts, match", [
    ({"max_iterations": None}, "max_iterations"),
    ({"max_iterations": float("inf")}, "max_iterations"),
    ({"max_iterations": float("nan")}, "max_iterations"),
    ({"max_iterations": "10"}, "max_iterations"),
    ({"max_iterations": 2.9}, "whole number"),
    ({"tolerance": None}, "tolerance"),
    ({"trim_fraction": "0.5"}, "trim_fraction"),
    ({"max_distance_mm": "5"}, "max_distance_mm"),
    ({"accelerate": "fast"}, "accelerate"),
    ({"speed": 1}, "unknown registration option"),
])
def test_wrong_option_types_are_kneenav_errors(opts, match):
    """Issue 9.1: these raised TypeError/ValueError/OverflowError or were truncated."""
    P = BOX.sample(50, np.random.default_rng(0))
    with pytest.raises(KneenavError, match=match):
        register(P, BOX, None, model="rigid", **opts)


@pytest.mark.parametrize("field, value, match", [
    ("model", "banana", "model must be one of"),
    ("rms_mm", -1.0, "rms_mm"),
    ("rms_mm", float("nan"), "rms_mm"),
    ("converged", "no", "true or false"),
    ("iterations", 2.5, "whole number"),
    ("n_points", True, "whole number"),
])
def test_damaged_result_files_are_refused(field, value, match):
    """Issue 9.2: from_json accepted model="banana", negative/NaN RMS, "converged": "no"."""
    P = BOX.sample(50, np.random.default_rng(0))
    d = rigid_icp(P, BOX, np.eye(4)).to_dict()
    assert RegistrationResult.from_dict(d).rms == d["rms_mm"]
    d[field] = value
    with pytest.raises(KneenavError, match=match):
        RegistrationResult.from_dict(d)
    with pytest.raises(KneenavError, match="no field"):
        RegistrationResult.from_dict({"transform": np.eye(4).tolist()})
    with pytest.raises(KneenavError, match="invalid"):
        RegistrationResult.from_json("{" + "[" * 100000)


@pytest.mark.parametrize("bad, match", [
    (np.ones((5, 3)) * (1 + 0j), "complex"),
    (np.ones((5, 3)) * (1 + 2j), "complex"),
    (np.ones((5, 3), dtype=bool), "true/false"),
    ([[10**400, 0, 0]] * 5, "numeric"),
])
def test_complex_boolean_and_overflowing_coordinates_are_refused(bad, match):
    """Issue 9.2: complex coordinates lost their imaginary part (a ComplexWarning only)."""
    with pytest.raises(KneenavError, match=match):
        register(bad, BOX, None, model="rigid")
    with pytest.raises(KneenavError, match=match):
        tf.as_points(bad)
    with pytest.raises(KneenavError, match="complex"):
        tf.as_transform(np.eye(4) * (1 + 1j))
