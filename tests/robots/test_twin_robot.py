"""The twin driver behind the Robot interface: connection guards, rates, stop."""

from __future__ import annotations

import numpy as np
import pytest

from backend.robots.base import GraspPhase, RobotNotConnectedError
from backend.robots.twin import TwinRobot


def test_every_call_needs_a_connection():
    robot = TwinRobot()
    for call in (
        lambda: robot.reset("cylinder", "far"),
        robot.read_state,
        lambda: robot.command_velocity(np.zeros(3), 0.002),
        robot.start_grasp,
        robot.stop,
    ):
        with pytest.raises(RobotNotConnectedError, match="connect"):
            call()
    robot.disconnect()  # idempotent, no error


def test_a_disconnected_robot_refuses_the_tick_calls():
    robot = TwinRobot()
    robot.connect()
    robot.read_state()
    robot.disconnect()
    for call in (robot.read_state, lambda: robot.command_velocity(np.zeros(3), 0.002)):
        with pytest.raises(RobotNotConnectedError, match="connect"):
            call()


@pytest.mark.parametrize("rate", [333.0, 0.0, -5.0, 1000.0])
def test_rate_must_divide_the_physics_rate(rate: float):
    with pytest.raises(ValueError, match="physics rate"):
        TwinRobot(control_rate_hz=rate)


def test_state_reports_the_start_pose_and_command_returns_what_was_sent(twin_robot):
    twin_robot.reset("golf_ball", "far")
    state = twin_robot.read_state()
    assert state.q.shape == state.dq.shape == (7,)
    assert state.quat_tcp.shape == (4,)
    assert state.grasp_phase is GraspPhase.IDLE
    assert state.grasp_succeeded is None
    assert 0.08 < state.gripper_opening < 0.09
    sent = twin_robot.command_velocity(np.array([0.05, 0.0, 0.0]), 0.002)
    assert np.allclose(sent, [0.05, 0.0, 0.0])
    assert np.all(twin_robot.command_velocity(np.zeros(3), 0.002) == 0.0)


def test_stop_aborts_a_running_grasp(twin_robot):
    twin_robot.reset("tomato_paste", "default")
    twin_robot.command_velocity(np.zeros(3), 0.002)
    assert twin_robot.start_grasp()
    twin_robot.command_velocity(np.zeros(3), 0.01)
    assert twin_robot.read_state().grasp_phase is GraspPhase.APPROACH
    p_before = twin_robot.read_state().p_tcp
    twin_robot.stop()
    state = twin_robot.read_state()
    assert state.grasp_phase is GraspPhase.FAILED
    assert state.grasp_succeeded is False
    for _ in range(50):  # the arm comes to rest instead of finishing the approach
        twin_robot.command_velocity(np.zeros(3), 0.002)
    moved = np.linalg.norm(twin_robot.read_state().p_tcp - p_before)
    assert moved < 0.005
