"""The paper's equations, pinned by property tests."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from backend.control.arbitration import (
    apply_goal_rule,
    arbitrate,
    disagreement_angle,
    robot_command,
)

coord = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
vec = st.tuples(coord, coord, coord).map(np.array)
alphas = st.floats(0.0, 1.0)
bad_numbers = st.sampled_from([math.nan, math.inf, -math.inf])


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def nonzero(v: np.ndarray, eps: float = 1e-6) -> bool:
    return bool(np.linalg.norm(v) > eps)


# --- robot_command ---------------------------------------------------------------


@given(vec, vec)
def test_robot_command_points_at_goal_with_the_paper_speed(p_ee: np.ndarray, p_goal: np.ndarray):
    a_robot = robot_command(p_ee, p_goal)
    dist = float(np.linalg.norm(p_goal - p_ee))
    assert a_robot.shape == (3,)
    if dist <= 0.005:
        assert np.all(a_robot == 0.0)
        return
    assert np.linalg.norm(a_robot) == pytest.approx(0.1 * min(1.0, dist / 0.05), rel=1e-9)
    assert np.allclose(unit(a_robot), unit(p_goal - p_ee), atol=1e-9)


@given(st.floats(0.0, 0.2))
def test_robot_command_slows_linearly_and_stops_within_tolerance(dist: float):
    a = robot_command(np.zeros(3), np.array([dist, 0.0, 0.0]), v_max=0.1, slow_radius=0.05)
    expected = 0.0 if dist <= 0.005 else 0.1 * min(1.0, dist / 0.05)
    assert float(np.linalg.norm(a)) == pytest.approx(expected, abs=1e-12)


@given(bad_numbers, st.integers(0, 2))
def test_robot_command_rejects_non_finite_positions(bad: float, index: int):
    p = np.zeros(3)
    p[index] = bad
    with pytest.raises(ValueError, match="finite"):
        robot_command(p, np.ones(3))
    with pytest.raises(ValueError, match="finite"):
        robot_command(np.ones(3), p)


def test_robot_command_rejects_bad_parameters():
    with pytest.raises(ValueError, match="v_max"):
        robot_command(np.zeros(3), np.ones(3), v_max=0.0)
    with pytest.raises(ValueError, match="slow_radius"):
        robot_command(np.zeros(3), np.ones(3), slow_radius=-1.0)
    with pytest.raises(ValueError, match="3-vector"):
        robot_command(np.zeros(2), np.ones(3))


# --- arbitrate --------------------------------------------------------------------


@given(vec, vec, alphas)
def test_arbitrate_keeps_the_user_speed(a_user: np.ndarray, a_robot: np.ndarray, alpha: float):
    a_out = arbitrate(a_user, a_robot, alpha)
    assert a_out.shape == (3,)
    speed = np.linalg.norm(a_out)
    assert speed == 0.0 or speed == pytest.approx(np.linalg.norm(a_user), rel=1e-9)


@given(vec, vec)
def test_alpha_zero_is_teleoperation(a_user: np.ndarray, a_robot: np.ndarray):
    assume(nonzero(a_user))
    assert np.allclose(arbitrate(a_user, a_robot, 0.0), a_user, atol=1e-12)


@given(vec, vec)
def test_alpha_one_takes_the_robot_direction(a_user: np.ndarray, a_robot: np.ndarray):
    assume(nonzero(a_user) and nonzero(a_robot))
    a_out = arbitrate(a_user, a_robot, 1.0)
    assert np.allclose(unit(a_out), unit(a_robot), atol=1e-9)
    assert np.linalg.norm(a_out) == pytest.approx(np.linalg.norm(a_user), rel=1e-9)


@given(vec, vec, alphas)
def test_blended_direction_is_the_normalized_weighted_sum(a_user, a_robot, alpha):
    assume(nonzero(a_user) and nonzero(a_robot))
    blend = alpha * unit(a_robot) + (1 - alpha) * unit(a_user)
    assume(np.linalg.norm(blend) > 1e-6)
    a_out = arbitrate(a_user, a_robot, alpha)
    assert np.allclose(unit(a_out), unit(blend), atol=1e-7)


@given(vec, alphas)
def test_zero_user_command_never_moves(a_robot: np.ndarray, alpha: float):
    assert np.all(arbitrate(np.zeros(3), a_robot, alpha) == 0.0)


@given(vec)
def test_zero_robot_command_at_alpha_one_is_zero(a_user: np.ndarray):
    """Full autonomy with the robot at its goal has no direction to take."""
    assert np.all(arbitrate(a_user, np.zeros(3), 1.0) == 0.0)


@given(vec.filter(nonzero), st.floats(0.01, 10.0))
def test_opposite_commands_cancel_at_one_half(a_user: np.ndarray, k: float):
    assert np.all(arbitrate(a_user, -k * a_user, 0.5) == 0.0)


@given(st.one_of(st.floats(max_value=-1e-12), st.floats(min_value=1.0 + 1e-12), bad_numbers))
def test_arbitrate_rejects_alpha_outside_unit_interval(alpha: float):
    with pytest.raises(ValueError, match="alpha"):
        arbitrate(np.ones(3), np.ones(3), alpha)


@given(bad_numbers, st.integers(0, 2), st.booleans())
def test_arbitrate_rejects_non_finite_commands(bad: float, index: int, user: bool):
    v = np.ones(3)
    v[index] = bad
    with pytest.raises(ValueError, match="finite"):
        arbitrate(v, np.ones(3), 0.5) if user else arbitrate(np.ones(3), v, 0.5)


# --- disagreement_angle -----------------------------------------------------------


@given(vec, vec)
def test_theta_d_lies_in_zero_to_pi(a_out: np.ndarray, a_user: np.ndarray):
    theta = disagreement_angle(a_out, a_user)
    if not (np.any(a_out) and np.any(a_user)):
        assert math.isnan(theta)
    else:
        assert 0.0 <= theta <= math.pi


@given(vec, vec)
def test_theta_d_is_zero_at_alpha_zero(a_user: np.ndarray, a_robot: np.ndarray):
    assume(nonzero(a_user))
    assert disagreement_angle(arbitrate(a_user, a_robot, 0.0), a_user) == pytest.approx(
        0.0, abs=1e-6
    )


@given(vec.filter(nonzero), vec.filter(nonzero))
def test_theta_d_matches_the_angle_between_vectors(a: np.ndarray, b: np.ndarray):
    cos = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    expected = math.acos(min(1.0, max(-1.0, cos)))
    assert disagreement_angle(a, b) == pytest.approx(expected, abs=1e-6)


def test_theta_d_known_values():
    x, y = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    assert disagreement_angle(x, y) == pytest.approx(math.pi / 2)
    assert disagreement_angle(x, -x) == pytest.approx(math.pi)
    assert math.isnan(disagreement_angle(np.zeros(3), x))


def test_theta_d_rejects_non_finite():
    with pytest.raises(ValueError, match="finite"):
        disagreement_angle(np.array([math.nan, 0, 0]), np.ones(3))


# --- the goal rule ----------------------------------------------------------------


@given(vec, st.floats(0.0, 1.0), vec)
def test_goal_rule_caps_approach_speed_by_the_robot_command(offset, alpha, a_user_dir):
    p_goal = np.array([0.5, 0.0, 0.2])
    p_ee = p_goal + 0.1 * offset
    a_user = 0.1 * a_user_dir
    a_robot = robot_command(p_ee, p_goal)
    a_out, _ = apply_goal_rule(arbitrate(a_user, a_robot, alpha), a_user, a_robot, p_ee, p_goal)
    to_goal = p_goal - p_ee
    dist = np.linalg.norm(to_goal)
    if dist <= 0.005:
        # At the goal: zero, or plain teleoperation away from it.
        assert np.all(a_out == 0.0) or (
            np.allclose(a_out, a_user) and float(np.dot(a_user, to_goal)) < 0
        )
    elif float(np.dot(a_out, to_goal)) > 0:
        assert np.linalg.norm(a_out) <= np.linalg.norm(a_robot) + 1e-12


@given(vec.filter(nonzero))
def test_goal_rule_never_traps_the_participant(direction):
    p_goal = np.array([0.5, 0.0, 0.2])
    p_ee = p_goal + np.array([0.001, 0.0, 0.0])
    a_user = 0.1 * unit(direction)
    a_robot = robot_command(p_ee, p_goal)
    a_out, _ = apply_goal_rule(arbitrate(a_user, a_robot, 0.5), a_user, a_robot, p_ee, p_goal)
    if float(np.dot(a_user, p_goal - p_ee)) < 0:
        assert np.allclose(a_out, a_user)
    else:
        assert np.all(a_out == 0.0)


def test_goal_rule_leaves_far_commands_alone():
    p_ee, p_goal = np.zeros(3), np.array([0.3, 0.0, 0.0])
    a_user = np.array([0.0, 0.1, 0.0])
    a_robot = robot_command(p_ee, p_goal)
    a_out = arbitrate(a_user, a_robot, 0.5)
    ruled, limited = apply_goal_rule(a_out, a_user, a_robot, p_ee, p_goal)
    assert not limited
    assert np.array_equal(ruled, a_out)
