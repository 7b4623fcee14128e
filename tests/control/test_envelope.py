"""The safety envelope on what the arm does: the loop on the real twin, stick held by a test.

Regression checks of the issue's cases on the twin side: the measured TCP speed after a
full-speed start, the record of a grasp's motion, the box enforced on the measured TCP
and the grasp's own path. (The adversarial property tests live with ``bench limits``.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from backend.control.loop import ControlLoop, LoopConfig
from backend.control.sample import Sample
from backend.inputs.state import InputState
from backend.robots.twin import TwinRobot
from backend.storage.recorder import MemoryRecorder
from sim.tasks import WORKSPACE_MAX, WORKSPACE_MIN, goal_position
from tests.sim._helpers import drive_to

PERIOD = 1.0 / 500.0
V_MAX = 0.1


@dataclass
class Stick:
    """An input source the test moves: every read is fresh (stamped ``now``)."""

    x: float = 0.0
    y: float = 0.0
    twist: float = 0.0
    grasp: bool = False
    alpha: float = 0.0

    def read(self, now: float) -> InputState:
        return InputState(self.x, self.y, self.twist, self.grasp, self.alpha, now)


def _loop(robot: TwinRobot, task: str, goal: str, stick: Stick) -> ControlLoop:
    robot.reset(task, goal)
    return ControlLoop(
        robot,
        stick,
        MemoryRecorder(),
        goal_position(task, goal),
        config=LoopConfig(alpha_fixed=0.0),
    )


def _ticks(loop: ControlLoop, n: int) -> list[Sample]:
    return [loop.tick(loop._tick * PERIOD) for _ in range(n)]


def test_full_stick_from_rest_stays_within_the_speed_bound(twin_robot: TwinRobot) -> None:
    """The issue's example: cylinder/far, alpha = 0, stick full +x from rest.

    The old servo had the TCP at 0.119 m/s 27 ticks later.
    """
    stick = Stick(x=1.0)
    samples = _ticks(_loop(twin_robot, "cylinder", "far", stick), 300)
    speeds = np.array([np.linalg.norm(s.v_measured) for s in samples])
    assert speeds.max() <= 1.05 * V_MAX
    assert speeds[100:].min() >= 0.095  # and it does go at full speed
    np.testing.assert_allclose(samples[-1].v_measured, [0.0, -V_MAX, 0.0], atol=0.003)


def test_the_record_shows_a_grasps_motion(twin_robot: TwinRobot) -> None:
    """During the grasp v_sent is the grasp's command (was 0) and v_measured the motion."""
    stick = Stick()
    loop = _loop(twin_robot, "cylinder", "near", stick)
    p_goal = goal_position("cylinder", "near")
    assert drive_to(twin_robot.twin, p_goal, dt=PERIOD).final_error_m < 0.001
    stick.grasp = True
    grasp = [s for s in _ticks(loop, 1500) if s.grasp_phase == "approach"]
    assert len(grasp) > 100
    sent = np.array([s.v_sent for s in grasp])
    measured = np.array([s.v_measured for s in grasp])
    assert np.max(sent[:, 0]) > 0.04  # the approach moves along +x ...
    assert np.max(measured[:, 0]) > 0.04  # ... and the arm does
    # v_measured is the arm's motion: the TCP's finite-difference velocity, one tick later
    p = np.array([s.p_tcp for s in grasp])
    fd = np.diff(p, axis=0) / PERIOD
    np.testing.assert_allclose(measured[1:], fd, atol=0.004)


def _excursion_mm(samples: list[Sample]) -> float:
    """Largest distance of the measured TCP beyond a face of the box (mm; 0 inside)."""
    p = np.array([s.p_tcp for s in samples])
    lo, hi = np.array(WORKSPACE_MIN), np.array(WORKSPACE_MAX)
    return float(max(0.0, np.max(lo - p), np.max(p - hi)) * 1e3)


def _hold(loop: ControlLoop, stick: Stick, n: int, **axes: float) -> list[Sample]:
    for name, value in axes.items():
        setattr(stick, name, value)
    return _ticks(loop, n)


def test_pushing_along_the_x_face_stays_on_it(twin_robot: TwinRobot) -> None:
    """Full +x into the face, then +x and +y together (old: 3 mm outside while held)."""
    stick = Stick()
    loop = _loop(twin_robot, "cylinder", "far", stick)
    samples = _hold(loop, stick, 1500, y=1.0)  # stick forward: +x
    assert samples[-1].p_tcp[0] == pytest.approx(WORKSPACE_MAX[0], abs=1e-3)  # at the face
    assert samples[-1].workspace_limited
    samples += _hold(loop, stick, 1500, x=-1.0, y=1.0)  # forward and left: +x +y
    samples += _hold(loop, stick, 1000, x=1.0, y=1.0)  # forward and right: +x -y
    y = np.array([s.p_tcp[1] for s in samples])
    assert y.max() > 0.15 and y[-1] < y.max() - 0.1  # it did slide along the face, both ways
    assert _excursion_mm(samples) <= 1.0
    assert max(np.linalg.norm(s.v_measured) for s in samples) <= 1.05 * V_MAX


def test_pressing_down_in_the_floor_corner_does_not_slide_out(twin_robot: TwinRobot) -> None:
    """At the (+x, -y) corner near the floor a pure -z is held for 6 s (old: 61 mm out)."""
    stick = Stick()
    loop = _loop(twin_robot, "cylinder", "far", stick)
    samples = _hold(loop, stick, 1500, y=1.0)  # to the +x face
    samples += _hold(loop, stick, 1500, x=1.0, y=1.0)  # into the (+x, -y) edge
    samples += _hold(loop, stick, 3000, x=0.0, y=0.0, twist=-1.0)  # down to the floor
    assert samples[-1].p_tcp[2] == pytest.approx(WORKSPACE_MIN[2], abs=1e-3)
    samples += _hold(loop, stick, 3000)  # and keep pressing
    assert _excursion_mm(samples) <= 1.0
    assert max(np.linalg.norm(s.v_measured) for s in samples) <= 1.05 * V_MAX


def _grasp(loop: ControlLoop, stick: Stick, n: int) -> list[Sample]:
    """Press the grasp button (stick released) and tick ``n`` times."""
    stick.x = stick.y = stick.twist = 0.0
    stick.grasp = True
    return _ticks(loop, n)


def test_grasp_at_the_x_face_is_refused_and_stays_inside(twin_robot: TwinRobot) -> None:
    """The approach would leave through +x (old: the TCP went to x = 0.93, face at 0.88)."""
    stick = Stick()
    loop = _loop(twin_robot, "cylinder", "far", stick)
    samples = _hold(loop, stick, 1500, y=1.0)
    samples += _grasp(loop, stick, 1500)
    assert all(s.grasp_phase == "idle" for s in samples)
    assert loop.grasp_refusals == 1
    assert loop.last_grasp_refusal is not None
    assert loop.last_grasp_refusal[1] == "too close to the workspace edge"
    assert _excursion_mm(samples) <= 1.0


def test_grasp_at_the_top_face_is_refused_and_stays_inside(twin_robot: TwinRobot) -> None:
    """The lift would leave through the top (old: z = 0.55, face at 0.50)."""
    stick = Stick()
    loop = _loop(twin_robot, "cylinder", "far", stick)
    samples = _hold(loop, stick, 1500, twist=1.0)
    assert samples[-1].p_tcp[2] == pytest.approx(WORKSPACE_MAX[2], abs=1e-3)
    samples += _grasp(loop, stick, 1500)
    assert all(s.grasp_phase == "idle" for s in samples)
    assert loop.grasp_refusals == 1
    assert _excursion_mm(samples) <= 1.0


def test_grasp_with_room_for_its_path_starts(twin_robot: TwinRobot) -> None:
    """6 cm from the +x face and 6 cm below the top: the grasp runs (and stays inside)."""
    stick = Stick()
    loop = _loop(twin_robot, "cylinder", "far", stick)
    twin = twin_robot.twin
    start = np.array([WORKSPACE_MAX[0] - 0.06, 0.0, WORKSPACE_MAX[2] - 0.06])
    assert drive_to(twin, start, dt=PERIOD).final_error_m < 0.001
    samples = _grasp(loop, stick, 2500)
    assert samples[1].grasp_phase == "approach"
    assert loop.grasp_refusals == 0
    assert _excursion_mm(samples) <= 1.0
