"""Safety clamps: never exceeded, never loosened, never trap the arm."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from backend.control.limits import Workspace, clamp_speed, clamp_to_workspace, is_stale

speeds = st.floats(-10.0, 10.0, allow_nan=False)
vec = st.tuples(speeds, speeds, speeds).map(np.array)
BOX = Workspace(lo=(0.2, -0.4, 0.05), hi=(0.8, 0.4, 0.6))
inside = st.tuples(st.floats(0.2, 0.8), st.floats(-0.4, 0.4), st.floats(0.05, 0.6)).map(np.array)


@given(vec, st.floats(0.001, 1.0))
def test_speed_never_exceeds_v_max_and_keeps_direction(v: np.ndarray, v_max: float):
    out, limited = clamp_speed(v, v_max)
    assert np.linalg.norm(out) <= v_max * (1 + 1e-12)
    assert limited == (np.linalg.norm(v) > v_max)
    if np.linalg.norm(v) > 0:
        assert np.allclose(out / max(np.linalg.norm(out), 1e-300), v / np.linalg.norm(v))


@given(st.sampled_from([math.nan, math.inf, -math.inf]), st.integers(0, 2))
def test_speed_clamp_zeroes_non_finite(bad: float, i: int):
    v = np.zeros(3)
    v[i] = bad
    out, limited = clamp_speed(v, 0.1)
    assert limited
    assert np.all(out == 0.0)


@given(inside, vec, st.floats(0.001, 0.05))
def test_workspace_clamp_never_leaves_the_box(p: np.ndarray, v: np.ndarray, dt: float):
    out, limited = clamp_to_workspace(v, p, BOX, dt)
    assert BOX.contains(p + out * dt, tol=1e-12)
    assert np.all(np.abs(out) <= np.abs(v) + 1e-15)  # only ever reduces
    assert np.all(out * v >= 0)  # never reverses a component
    assert limited == (not np.array_equal(out, v))


@given(vec, st.floats(0.001, 0.05))
def test_workspace_clamp_lets_an_outside_tcp_return(v: np.ndarray, dt: float):
    p = np.array([0.9, 0.0, 0.3])  # past the +x face
    out, _ = clamp_to_workspace(v, p, BOX, dt)
    assert out[0] <= 0.0
    if v[0] < 0:
        assert out[0] == v[0]


def test_workspace_rejects_bad_bounds():
    with pytest.raises(ValueError, match="axis y"):
        Workspace(lo=(0.0, 1.0, 0.0), hi=(1.0, 0.0, 1.0))


@given(st.floats(allow_nan=True), st.floats(0.001, 1.0))
def test_is_stale(age: float, max_age: float):
    assert is_stale(age, max_age) == (not (0.0 <= age <= max_age))
