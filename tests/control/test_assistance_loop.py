"""The agency cap and goal inference in the control loop, on the real twin."""

from __future__ import annotations

import math

import numpy as np
import pytest

from backend.control.loop import LoopConfig
from backend.control.scripted_trial import run_scripted_trial
from sim.tasks import goal_position

THETA_MAX_RAD = math.radians(20.0)


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    return math.atan2(float(np.linalg.norm(np.cross(a, b))), float(np.dot(a, b)))


def test_agency_cap_keeps_every_driven_command_within_theta_max(twin_robot):
    result = run_scripted_trial(
        twin_robot,
        "cylinder",
        "far",
        seed=4,
        config=LoopConfig(alpha_fixed=0.9),
        timeout_s=20.0,
        setup=lambda loop: loop.set_agency_cap(THETA_MAX_RAD),
    )
    samples = result.samples.samples
    driven = [
        s
        for s in samples
        if np.linalg.norm(s.a_user) > 0 and np.linalg.norm(s.a_out) > 0 and not s.workspace_limited
    ]
    assert len(driven) > 500
    assert max(s.theta_d for s in driven) <= THETA_MAX_RAD + 1e-7
    for s in samples:
        assert s.alpha == 0.9  # the requested alpha is recorded as requested
        assert s.alpha_used is not None and s.alpha_used <= s.alpha
        assert s.alpha_capped == (s.alpha_used < s.alpha)
    capped = [s for s in driven if s.alpha_capped]
    assert capped, "a participant heading off the straight line must have bound the cap"
    # where it bound, the command sits on the cone's edge (the cap is the largest alpha)
    assert np.median([s.theta_d for s in capped]) == pytest.approx(THETA_MAX_RAD, abs=1e-6)


def test_without_the_cap_the_same_trial_departs_further_than_theta_max(twin_robot):
    """The cap test above can fail: uncapped, alpha 0.9 leaves the 20 degree cone."""
    result = run_scripted_trial(
        twin_robot, "cylinder", "far", seed=4, config=LoopConfig(alpha_fixed=0.9), timeout_s=20.0
    )
    theta = [s.theta_d for s in result.samples.samples if not math.isnan(s.theta_d)]
    assert max(theta) > THETA_MAX_RAD + 0.05
    assert all(s.alpha_used == s.alpha and not s.alpha_capped for s in result.samples.samples)


def test_goal_inference_assists_toward_the_object_the_participant_heads_for(twin_robot):
    candidates = np.array([goal_position("cylinder", "near"), goal_position("golf_ball", "near")])
    result = run_scripted_trial(
        twin_robot,
        "cylinder",
        "near",
        seed=5,
        config=LoopConfig(alpha_fixed=0.5),
        timeout_s=20.0,
        setup=lambda loop: loop.set_goal_inference(candidates),
    )
    samples = result.samples.samples
    assert all(len(s.goal_posterior) == 2 for s in samples)
    assert all(math.isclose(sum(s.goal_posterior), 1.0) for s in samples)
    assert samples[0].goal_inferred is None
    assert np.all(samples[0].a_robot == 0.0)  # unsure at the start: no assistance
    inferred = [s.goal_inferred for s in samples if s.goal_inferred is not None]
    assert inferred and set(inferred[len(inferred) // 10 :]) == {0}
    for s in samples:
        if s.goal_inferred is None:
            assert np.all(s.a_robot == 0.0)
        elif np.linalg.norm(s.a_robot) > 0:
            heading = candidates[s.goal_inferred] - s.p_tcp
            assert angle_between(s.a_robot, heading) < 1e-6
    assert result.grasp_succeeded is True
