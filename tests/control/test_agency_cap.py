"""The agency cap (``agency_cap`` assistance): alpha capped so theta_d <= theta_max."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from backend.control.arbitration import (
    agency_cap_alpha,
    arbitrate,
    disagreement_angle,
)

coord = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
vec = st.tuples(coord, coord, coord).map(np.array)
alphas = st.floats(0.0, 1.0)
theta_maxes = st.floats(0.01, math.pi)
#: Float tolerance of an angle computed from a blend normalised in double precision.
ANGLE_TOL_RAD = 1e-7


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    return float(math.atan2(np.linalg.norm(np.cross(a, b)), float(np.dot(a, b))))


def nonzero(v: np.ndarray, eps: float = 1e-6) -> bool:
    return bool(np.linalg.norm(v) > eps)


@given(vec, vec, alphas, theta_maxes)
def test_the_executed_command_stays_within_theta_max_of_the_user(a_user, a_robot, alpha, theta_max):
    alpha_used, _ = agency_cap_alpha(a_user, a_robot, alpha, theta_max)
    a_out = arbitrate(a_user, a_robot, alpha_used)
    theta_d = disagreement_angle(a_out, a_user)
    # NaN: no motion at all (zero user command, or the opposite directions cancelled).
    assert math.isnan(theta_d) or theta_d <= theta_max + ANGLE_TOL_RAD


@given(vec, vec, alphas, theta_maxes)
def test_alpha_used_is_never_above_the_requested_and_never_below_zero(
    a_user, a_robot, alpha, theta_max
):
    alpha_used, bound = agency_cap_alpha(a_user, a_robot, alpha, theta_max)
    assert 0.0 <= alpha_used <= alpha
    assert bound == (alpha_used < alpha)


@given(vec, vec, alphas, theta_maxes)
def test_alpha_used_is_the_requested_when_the_requested_keeps_within_theta_max(
    a_user, a_robot, alpha, theta_max
):
    """Not binding = Eq. 1 at the requested alpha already keeps theta_d <= theta_max."""
    assume(nonzero(a_user) and nonzero(a_robot))
    theta_requested = disagreement_angle(arbitrate(a_user, a_robot, alpha), a_user)
    assume(not math.isnan(theta_requested))
    assume(theta_requested < theta_max - 1e-6)
    assert agency_cap_alpha(a_user, a_robot, alpha, theta_max) == (alpha, False)


def unit_perpendicular(u: np.ndarray, w: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to unit ``u``: ``w`` less its ``u`` part, or a fallback."""
    for candidate in (w, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])):
        p = candidate - float(np.dot(candidate, u)) * u
        if np.linalg.norm(p) > 1e-3:
            return p / np.linalg.norm(p)
    raise AssertionError("unreachable: two axes cannot both be parallel to u")


@given(
    vec.filter(lambda v: nonzero(v, 1e-3)),
    vec,
    st.floats(1e-3, 10.0),
    theta_maxes.filter(lambda t: t < math.pi - 2e-3),
    st.floats(0.0, 1.0),
    st.floats(1e-3, 1.0),
)
def test_when_the_cap_binds_theta_d_is_exactly_theta_max(
    a_user, across, robot_speed, theta_max, where_phi, where_alpha
):
    """The cap is the largest alpha: binding puts the command on the cone's edge, not inside.

    Built so that the cap binds (rather than filtered for it): a_robot at an angle phi in
    (theta_max, pi) from a_user, and a requested alpha above the cap.
    """
    u = a_user / np.linalg.norm(a_user)
    phi = theta_max + 1e-3 + where_phi * (math.pi - 2e-3 - theta_max - 1e-3)
    a_robot = robot_speed * (math.cos(phi) * u + math.sin(phi) * unit_perpendicular(u, across))
    alpha_cap, bound_at_one = agency_cap_alpha(a_user, a_robot, 1.0, theta_max)
    assert bound_at_one  # phi > theta_max: alpha = 1 would execute a_robot, beyond the cone
    alpha = alpha_cap + where_alpha * (1.0 - alpha_cap)
    alpha_used, bound = agency_cap_alpha(a_user, a_robot, alpha, theta_max)
    assert bound and alpha_used == pytest.approx(alpha_cap, abs=1e-12)
    theta_d = disagreement_angle(arbitrate(a_user, a_robot, alpha_used), a_user)
    assert theta_d == pytest.approx(theta_max, abs=1e-6)


@given(vec, vec, alphas, theta_maxes, vec, st.floats(-0.01, 0.01), st.floats(1e-4, 1e-2))
def test_alpha_used_is_lipschitz_continuous_in_the_inputs(
    a_user, a_robot, alpha, theta_max, direction, d_alpha, step
):
    """|Δ alpha_used| <= |Δ alpha_requested| + |Δ phi| / sin(theta_max).

    phi is the angle between a_user and a_robot. Tested away from the degenerate
    points: both commands at least 0.1 long (so a small change of a vector is a
    small change of its direction), theta_max in [0.01, pi - 0.01] (at pi the
    bound is vacuous, never binding; near 0 the slope bound 1/sin grows without limit).
    """
    assume(np.linalg.norm(a_user) > 0.1 and np.linalg.norm(a_robot) > 0.1)
    assume(theta_max < math.pi - 0.01)
    alpha2 = min(1.0, max(0.0, alpha + d_alpha))
    a_robot2 = a_robot + step * direction
    assume(np.linalg.norm(a_robot2) > 0.1)
    used1, _ = agency_cap_alpha(a_user, a_robot, alpha, theta_max)
    used2, _ = agency_cap_alpha(a_user, a_robot2, alpha2, theta_max)
    d_phi = abs(angle_between(a_user, a_robot2) - angle_between(a_user, a_robot))
    assert abs(used2 - used1) <= abs(alpha2 - alpha) + d_phi / math.sin(theta_max) + 1e-9


def test_a_perpendicular_robot_command_caps_alpha_at_the_closed_form():
    # phi = 90 deg, theta_max = 30 deg: tan(30) = a / (1 - a) -> a = tan30 / (1 + tan30).
    alpha_used, bound = agency_cap_alpha([1, 0, 0], [0, 1, 0], 0.9, math.radians(30))
    assert bound
    t = math.tan(math.radians(30))
    assert alpha_used == pytest.approx(t / (1 + t), abs=1e-12)


def test_zero_commands_never_bind():
    assert agency_cap_alpha([0, 0, 0], [0, 1, 0], 0.8, 0.1) == (0.8, False)
    assert agency_cap_alpha([1, 0, 0], [0, 0, 0], 0.8, 0.1) == (0.8, False)


def test_opposite_commands_cap_at_one_half_and_the_arm_does_not_move_against_the_user():
    alpha_used, bound = agency_cap_alpha([1, 0, 0], [-1, 0, 0], 0.9, math.radians(20))
    assert bound and alpha_used == pytest.approx(0.5)
    a_out = arbitrate([1, 0, 0], [-1, 0, 0], alpha_used)
    assert float(np.dot(a_out, [1, 0, 0])) >= 0.0


@pytest.mark.parametrize("bad", [0.0, -0.1, math.pi + 0.01, math.nan, True])
def test_theta_max_outside_zero_to_pi_is_refused(bad):
    with pytest.raises(ValueError, match="theta_max"):
        agency_cap_alpha([1, 0, 0], [0, 1, 0], 0.5, bad)


def test_alpha_outside_zero_to_one_is_refused():
    with pytest.raises(ValueError, match="alpha"):
        agency_cap_alpha([1, 0, 0], [0, 1, 0], 1.5, 0.5)
