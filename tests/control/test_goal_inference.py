"""Goal inference: a recursive Bayesian posterior over the candidate goals."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from backend.control.goal_inference import (
    GoalInferenceConfig,
    check_goals,
    inferred_goal,
    uniform_posterior,
    update_posterior,
)
from sim.tasks import START_TCP_POSITION, goal_position

CONFIG = GoalInferenceConfig()
DT_S = 0.002  # the twin's 500 Hz
#: The two experimental objects' near placements: left and right of the start pose.
GOALS = (
    tuple(goal_position("cylinder", "near").tolist()),
    tuple(goal_position("golf_ball", "near").tolist()),
)

coord = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(coord, coord, coord)


def approach(
    start: np.ndarray, goal_index: int, seconds: float, posterior=None, speed_m_s: float = 0.1
):
    """A user driving straight at GOALS[goal_index]: the posterior after each tick."""
    p = np.array(start, dtype=float)
    post = posterior or uniform_posterior(len(GOALS))
    history = []
    for _ in range(round(seconds / DT_S)):
        d = np.array(GOALS[goal_index]) - p
        dist = float(np.linalg.norm(d))
        a_user = d / dist * speed_m_s if dist > 0.01 else np.zeros(3)
        post = update_posterior(post, tuple(p), tuple(a_user), GOALS, DT_S, CONFIG)
        p = p + a_user * DT_S
        history.append(post)
    return p, history


@pytest.mark.parametrize("goal_index", [0, 1])
def test_a_straight_approach_converges_on_its_goal(goal_index):
    _, history = approach(START_TCP_POSITION, goal_index, seconds=2.0)
    first_confident = next(
        i for i, post in enumerate(history) if inferred_goal(post, CONFIG.threshold) is not None
    )
    assert inferred_goal(history[first_confident], CONFIG.threshold) == goal_index
    assert first_confident * DT_S < 1.0  # within the first second of a ~3 s approach
    # and it stays there for the rest of the approach
    assert all(
        inferred_goal(post, CONFIG.threshold) == goal_index for post in history[first_confident:]
    )


def test_switching_goal_midway_switches_the_inferred_goal():
    p, history = approach(START_TCP_POSITION, 0, seconds=1.0)
    assert inferred_goal(history[-1], CONFIG.threshold) == 0
    _, after = approach(p, 1, seconds=2.0, posterior=history[-1])
    switched = [i for i, post in enumerate(after) if inferred_goal(post, CONFIG.threshold) == 1]
    assert switched, "the posterior never followed the new goal"
    assert switched[0] * DT_S < 1.5
    assert inferred_goal(after[-1], CONFIG.threshold) == 1


def test_no_goal_is_inferred_while_the_user_moves_between_the_goals():
    """Heading straight up between two mirror-image goals: no evidence for either."""
    mirrored = ((0.69, -0.12, 0.1), (0.69, 0.12, 0.1))
    post = uniform_posterior(2)
    p = np.array(START_TCP_POSITION)
    for _ in range(1000):
        post = update_posterior(post, tuple(p), (0.0, 0.0, 0.1), mirrored, DT_S, CONFIG)
        p = p + np.array([0.0, 0.0, 0.1]) * DT_S
    assert inferred_goal(post, CONFIG.threshold) is None
    assert post == pytest.approx((0.5, 0.5), abs=0.02)


def test_no_input_carries_no_evidence_and_the_belief_relaxes_to_uniform():
    _, history = approach(START_TCP_POSITION, 0, seconds=1.0)
    post = history[-1]
    for _ in range(5000):  # 10 s of no command
        post = update_posterior(post, GOALS[0], (0.0, 0.0, 0.0), GOALS, DT_S, CONFIG)
    assert inferred_goal(post, CONFIG.threshold) is None
    assert post == pytest.approx((0.5, 0.5), abs=0.01)


@given(
    st.lists(st.tuples(vec3, vec3), min_size=1, max_size=60),
    st.integers(2, 3),
    st.floats(1e-4, 0.05),
    st.floats(0.1, 100.0),
)
def test_the_posterior_sums_to_one_and_stays_strictly_inside_zero_one(
    steps, n_goals, dt_s, evidence_rate
):
    config = GoalInferenceConfig(evidence_rate_per_s=evidence_rate)
    goals = ((0.7, -0.1, 0.1), (0.7, 0.1, 0.1), (0.85, 0.0, 0.1))[:n_goals]
    post = uniform_posterior(n_goals)
    for p_tcp, a_user in steps:
        post = update_posterior(post, p_tcp, a_user, goals, dt_s, config)
        assert math.fsum(post) == pytest.approx(1.0, abs=1e-12)
        assert all(0.0 < p < 1.0 for p in post)


@given(vec3, vec3, st.floats(1e-4, 0.05))
def test_pointing_closer_to_a_goal_never_lowers_its_posterior_relative_to_the_others(
    p_tcp, a_user, dt_s
):
    """Bayes with an angle likelihood: the goal best aligned with the command gains the most."""
    goals = ((0.7, -0.1, 0.1), (0.7, 0.1, 0.1))
    post = update_posterior((0.5, 0.5), p_tcp, a_user, goals, dt_s, CONFIG)
    cos = []
    for g in goals:
        d = np.array(g) - np.array(p_tcp)
        u = np.array(a_user)
        if np.linalg.norm(u) == 0 or np.linalg.norm(d) <= CONFIG.goal_tol_m:
            return
        cos.append(float(d @ u / np.linalg.norm(d) / np.linalg.norm(u)))
    if cos[0] > cos[1] + 1e-9:
        assert post[0] >= post[1]
    elif cos[1] > cos[0] + 1e-9:
        assert post[1] >= post[0]


def test_bad_settings_and_goals_are_refused():
    with pytest.raises(ValueError, match="threshold"):
        GoalInferenceConfig(threshold=1.0)
    with pytest.raises(ValueError, match="2 to 3"):
        check_goals([(0.0, 0.0, 0.0)])
    with pytest.raises(ValueError, match="finite"):
        check_goals([(0.0, 0.0, math.nan), (1.0, 0.0, 0.0)])
    with pytest.raises(ValueError, match="dt_s"):
        update_posterior((0.5, 0.5), (0, 0, 0), (1, 0, 0), GOALS, 0.0, CONFIG)
