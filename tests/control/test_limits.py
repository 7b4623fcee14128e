"""Safety clamps: never exceeded, never loosened, never trap the arm."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.control.limits import (
    Workspace,
    brake_to_workspace,
    brake_to_workspace3,
    clamp_speed,
    clamp_to_workspace,
    is_stale,
)

speeds = st.floats(-10.0, 10.0, allow_nan=False)
vec = st.tuples(speeds, speeds, speeds).map(np.array)
BOX = Workspace(lo=(0.2, -0.4, 0.05), hi=(0.8, 0.4, 0.6))
inside = st.tuples(st.floats(0.2, 0.8), st.floats(-0.4, 0.4), st.floats(0.05, 0.6)).map(np.array)
#: Anywhere near the box: inside it, on a face, or up to 0.1 m outside (pushed by contact).
around = st.tuples(st.floats(0.1, 0.9), st.floats(-0.5, 0.5), st.floats(-0.05, 0.7)).map(np.array)
taus = st.floats(0.005, 1.0)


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


@given(around, vec, taus)
def test_brake_limits_speed_toward_each_face_by_the_distance(
    p: np.ndarray, v: np.ndarray, tau: float
):
    """v toward a face <= max(0, d) / tau; away from a face unchanged; never faster."""
    out, limited = brake_to_workspace(v, p, BOX, tau)
    lo, hi = np.array(BOX.lo), np.array(BOX.hi)
    for i in range(3):
        if v[i] > 0:
            assert 0.0 <= out[i] <= max(0.0, hi[i] - p[i]) / tau * (1 + 1e-12)
        elif v[i] < 0:
            assert 0.0 >= out[i] >= -max(0.0, p[i] - lo[i]) / tau * (1 + 1e-12)
        else:
            assert out[i] == 0.0
        assert abs(out[i]) <= abs(v[i])
        if out[i] != v[i]:
            assert limited
    assert limited == (not np.array_equal(out, v))


@given(around, vec, taus)
def test_brake_lets_an_outside_tcp_only_move_back_in(p: np.ndarray, v: np.ndarray, tau: float):
    out, _ = brake_to_workspace(v, p, BOX, tau)
    lo, hi = np.array(BOX.lo), np.array(BOX.hi)
    for i in range(3):
        if p[i] >= hi[i]:
            assert out[i] <= 0.0
            if v[i] < 0:
                assert out[i] == v[i] or p[i] - lo[i] < -v[i] * tau  # back in: free
        if p[i] <= lo[i]:
            assert out[i] >= 0.0


@settings(deadline=None, max_examples=50)
@given(vec, taus)
def test_brake_stops_on_the_face_when_integrated(v: np.ndarray, tau: float):
    """Integrating the braked command, with an arm lagging 1/4 tau, never crosses a face."""
    p = [0.5, 0.0, 0.3]
    vel = [0.0, 0.0, 0.0]
    dt = tau / 25.0
    k = dt / (tau / 4.0)  # a first-order arm 4x faster than the brake
    vx, vy, vz = v.tolist()
    for _ in range(400):
        cmd, _ = brake_to_workspace3((vx, vy, vz), (p[0], p[1], p[2]), BOX, tau)
        for i in range(3):
            vel[i] += (cmd[i] - vel[i]) * k
            p[i] += vel[i] * dt
            assert BOX.lo[i] - 1e-9 <= p[i] <= BOX.hi[i] + 1e-9


def test_brake_rejects_a_non_positive_time_constant():
    with pytest.raises(ValueError, match="tau_s"):
        brake_to_workspace(np.zeros(3), np.array([0.5, 0.0, 0.3]), BOX, 0.0)
