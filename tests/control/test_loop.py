"""The control loop on the real twin, driven by the scripted participant."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from backend.control.loop import ControlLoop, LoopConfig, RealTimeClock, SimulatedClock
from backend.control.scripted_trial import run_scripted_trial
from backend.inputs.joystick import joystick_to_velocity
from backend.inputs.scripted import DialPolicy, ParticipantProfile
from backend.inputs.state import InputState, LatestInput
from backend.robots.base import RobotNotConnectedError
from backend.robots.twin import TwinRobot
from backend.storage.recorder import MemoryRecorder
from sim.tasks import START_TCP_POSITION, TASK_NAMES, goal_names, goal_position

ALL_GOALS = [(task, goal) for task in TASK_NAMES for goal in goal_names(task)]
PERIOD = 1.0 / 500.0


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    return math.atan2(float(np.linalg.norm(np.cross(a, b))), float(np.dot(a, b)))


@pytest.mark.parametrize(("task", "goal"), ALL_GOALS)
def test_full_autonomy_reaches_each_goal_along_the_straight_line(twin_robot, task, goal):
    result = run_scripted_trial(
        twin_robot, task, goal, seed=1, config=LoopConfig(alpha_fixed=1.0), timeout_s=20.0
    )
    p = np.array([s.p_tcp for s in result.samples.samples])
    p_goal = goal_position(task, goal)
    dist = np.linalg.norm(p - p_goal, axis=1)
    arrived = int(np.argmax(dist <= 0.005 + 1e-4))
    assert dist[arrived] <= 0.005 + 1e-4, f"never reached the goal, closest {dist.min():.4f} m"
    path = float(np.linalg.norm(np.diff(p[: arrived + 1], axis=0), axis=1).sum())
    straight = float(np.linalg.norm(p_goal - p[0]))
    assert path <= 1.05 * straight, f"path {path:.4f} m vs straight line {straight:.4f} m"
    assert result.grasp_succeeded is True


def test_teleoperation_follows_the_user_direction(twin_robot):
    result = run_scripted_trial(
        twin_robot, "golf_ball", "near", seed=2, config=LoopConfig(alpha_fixed=0.0)
    )
    samples = result.samples.samples
    angles = []
    for before, s, after in zip(samples, samples[5:], samples[10:], strict=False):
        if np.linalg.norm(s.a_user) < 0.02 or s.goal_limited or s.grasp_phase != "idle":
            continue
        assert np.allclose(s.a_out, s.a_user)  # alpha = 0: the command is the user's
        v_tcp = (after.p_tcp - before.p_tcp) / (after.t - before.t)
        angles.append(angle_between(v_tcp, s.a_user))
    assert len(angles) > 500
    assert np.degrees(np.median(angles)) < 3.0
    assert np.degrees(np.percentile(angles, 95)) < 10.0
    assert result.grasp_succeeded is True


def test_stale_input_stops_the_arm_within_timeout_plus_one_tick(twin_robot):
    silent_at = 1.0
    result = run_scripted_trial(
        twin_robot,
        "cylinder",
        "far",
        seed=3,
        config=LoopConfig(alpha_fixed=0.5),
        silent_after_s=silent_at,
        timeout_s=2.0,
    )
    samples = result.samples.samples
    last_read = max(s.t - s.input_age for s in samples if s.t < silent_at)
    moving = [s for s in samples if s.t < silent_at and np.linalg.norm(s.v_sent) > 0.02]
    assert moving, "the arm should have been moving before the input went silent"
    deadline = last_read + 0.1 + PERIOD
    after = [s for s in samples if s.t >= deadline]
    assert after
    assert all(s.stale_input for s in after)
    assert all(not np.any(s.a_out) and not np.any(s.v_sent) for s in after)
    # The arm physically comes to rest: no more than 2 mm of travel once the command is zero.
    travel = np.linalg.norm(after[-1].p_tcp - after[0].p_tcp)
    assert travel < 0.002
    assert np.linalg.norm(after[-1].dq) < 1e-2


def test_every_tick_records_one_sample_without_gaps(twin_robot):
    result = run_scripted_trial(twin_robot, "tomato_paste", "default", seed=4, timeout_s=3.0)
    samples = result.samples.samples
    assert len(samples) == result.stats.ticks == 1500
    assert [s.tick for s in samples] == list(range(len(samples)))
    t = np.array([s.t for s in samples])
    assert np.all(np.diff(t) > 0)
    assert np.allclose(np.diff(t), PERIOD)
    assert result.stats.missed_ticks == 0


def test_real_time_clock_records_strictly_increasing_ticks(twin_robot):
    twin_robot.reset("cylinder", "near")
    box = LatestInput()
    clock = RealTimeClock()
    loop = ControlLoop(
        twin_robot,
        box,
        MemoryRecorder(),
        goal_position("cylinder", "near"),
        clock=clock,
        on_tick=lambda s: box.put(
            InputState(x=0.0, y=0.5, twist=0.0, grasp=False, alpha=0.5, t_read=s.t)
        ),
    )
    stats = loop.run(duration_s=0.3)
    samples = loop.recorder.samples  # type: ignore[attr-defined]
    assert [s.tick for s in samples] == list(range(stats.ticks))
    assert np.all(np.diff([s.t for s in samples]) > 0)
    assert stats.ticks + stats.missed_ticks == 150


def test_same_seed_same_trial(twin_robot):
    profile = ParticipantProfile(dial=DialPolicy(mode="wander"))
    a = run_scripted_trial(twin_robot, "cylinder", "near", seed=7, profile=profile)
    b = run_scripted_trial(twin_robot, "cylinder", "near", seed=7, profile=profile)
    c = run_scripted_trial(twin_robot, "cylinder", "near", seed=8, profile=profile)
    pa = np.array([s.p_tcp for s in a.samples.samples])
    pb = np.array([s.p_tcp for s in b.samples.samples])
    assert pa.shape == pb.shape
    assert np.array_equal(pa, pb)
    assert [s.alpha for s in a.samples.samples] == [s.alpha for s in b.samples.samples]
    assert len(c.samples) != len(a.samples) or not np.array_equal(
        pa, np.array([s.p_tcp for s in c.samples.samples])
    )


def test_dial_sets_alpha_and_fixed_alpha_overrides_it(twin_robot):
    profile = ParticipantProfile(dial=DialPolicy(mode="wander", changes_per_s=2.0))
    dial = run_scripted_trial(twin_robot, "cylinder", "far", seed=5, profile=profile)
    alphas = {s.alpha for s in dial.samples.samples}
    assert len(alphas) > 2
    assert dial.participant.alpha_changes > 0
    fixed = run_scripted_trial(
        twin_robot,
        "cylinder",
        "far",
        seed=5,
        profile=profile,
        config=LoopConfig(alpha_fixed=0.25),
        timeout_s=2.0,
    )
    assert {s.alpha for s in fixed.samples.samples} == {0.25}


def test_grasp_button_runs_the_grasp_and_ignores_the_stick(twin_robot):
    twin_robot.reset("tomato_paste", "default")
    p_goal = goal_position("tomato_paste", "default")
    box = LatestInput()
    loop = ControlLoop(twin_robot, box, MemoryRecorder(), p_goal, clock=SimulatedClock())
    box.put(InputState(x=1.0, y=1.0, twist=1.0, grasp=True, alpha=0.5, t_read=0.0))
    first = loop.tick(0.0)
    assert first.grasp_button
    second = loop.tick(PERIOD)
    assert second.grasp_phase == "approach"
    assert not np.any(second.a_out)


def test_loop_settings_are_validated():
    with pytest.raises(ValueError, match="alpha_fixed"):
        LoopConfig(alpha_fixed=1.5)
    with pytest.raises(ValueError, match="rate_hz"):
        LoopConfig(rate_hz=0.0)


def test_commands_need_a_connection():
    robot = TwinRobot()
    with pytest.raises(RobotNotConnectedError, match="connect"):
        robot.read_state()


def test_start_pose_is_where_tasks_say(twin_robot):
    twin_robot.reset("cylinder", "far")
    assert np.allclose(twin_robot.read_state().p_tcp, START_TCP_POSITION, atol=2e-3)


class _LateClock(SimulatedClock):
    """Simulated time that wakes ``late_s`` late for the deadlines in ``late_at`` (indices)."""

    def __init__(self, period_s: float, late_at: set[int], late_s: float) -> None:
        super().__init__()
        self.period_s, self.late_at, self.late_s = period_s, late_at, late_s

    def sleep_until(self, deadline: float) -> None:
        super().sleep_until(deadline)
        if round(deadline / self.period_s) in self.late_at:
            self._now += self.late_s


@pytest.mark.parametrize("late_index", [0, 10, 147, 148, 149])
def test_every_deadline_of_a_run_is_ticked_or_missed_once_even_when_late_at_the_end(
    twin_robot, late_index
):
    twin_robot.reset("cylinder", "near")
    clock = _LateClock(0.002, {late_index}, 0.00408)  # two periods and a bit
    loop = ControlLoop(
        twin_robot, LatestInput(), MemoryRecorder(), goal_position("cylinder", "near"), clock=clock
    )
    stats = loop.run(duration_s=0.3)
    assert stats.ticks + stats.missed_ticks == 150
    assert stats.missed_ticks == min(2, 150 - late_index)
    assert all(s.t < 0.3 for s in loop.recorder.samples)  # type: ignore[attr-defined]


def test_a_user_follows_every_new_input_and_the_speed_limit_in_force(twin_robot):
    """a_user is worked out once per input; a new input or new settings recompute it."""
    twin_robot.reset("cylinder", "near")
    box = LatestInput()
    loop = ControlLoop(
        twin_robot, box, MemoryRecorder(), goal_position("cylinder", "near"), clock=SimulatedClock()
    )
    forward = InputState(x=0.0, y=0.8, twist=0.0, grasp=False, alpha=0.0, t_read=0.0)
    left = InputState(x=-0.6, y=0.0, twist=0.3, grasp=False, alpha=0.0, t_read=0.002)
    t = 0.0
    for inp, v_max in [(forward, 0.1), (forward, 0.1), (left, 0.1), (left, 0.05), (forward, 0.05)]:
        box.put(inp)
        if v_max != loop.config.v_max:  # the same settings object otherwise: the cache may hit
            loop.config = replace(loop.config, v_max=v_max)
        sample = loop.tick(t)
        expected = joystick_to_velocity(inp, v_max=v_max)
        assert np.allclose(sample.a_user, expected), (inp, v_max)
        t += PERIOD
