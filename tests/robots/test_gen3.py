"""The Gen3 driver against the Kortex emulator: units, frames, limits, stops, faults."""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Iterator

import mujoco
import numpy as np
import pytest

from backend.control.service import wait_until
from backend.robots.base import GraspPhase, RobotError, RobotState
from backend.robots.gen3 import Gen3Config, Gen3Robot
from backend.robots.kortex_emulator import EmulatorConfig
from backend.robots.kortex_emulator.robot import EmulatedGen3
from backend.robots.kortex_frames import rotation_vector
from sim import scene, tasks

PERIOD_S = 1.0 / 40.0
#: Generous timeouts: a shared test machine can hold a thread off for 100+ ms, and these
#: tests are about behaviour, not timing (the defaults are 0.1 s).
CONFIG = Gen3Config(command_timeout_s=0.3, feedback_timeout_s=0.5)


@pytest.fixture
def gen3() -> Iterator[EmulatedGen3]:
    robot = EmulatedGen3(CONFIG, emulator=EmulatorConfig(twist_latency_s=0.01))
    robot.connect()
    robot.reset("cylinder", "far")
    yield robot
    robot.disconnect()


def drive(robot: Gen3Robot, v: tuple[float, float, float], seconds: float) -> list[RobotState]:
    """The loop's side: command ``v`` (m/s, base) at 40 Hz for ``seconds``; the states read."""
    states = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        states.append(robot.read_state())
        robot.command_velocity(np.array(v), PERIOD_S)
        time.sleep(PERIOD_S)
    return states


def twists(robot: EmulatedGen3) -> list[tuple[tuple[float, ...], tuple[float, ...], int]]:
    return [detail for _, _, detail in robot.arm.calls_named("SendTwistCommand")]


def test_connects_with_a_session_on_each_router_and_single_level_servoing(gen3):
    kinds = sorted(kind for kind, _, _ in gen3.arm.sessions)
    assert kinds == ["TCP", "UDP"]
    assert all(s > 0 and c > 0 for _, s, c in gen3.arm.sessions)
    assert [d for _, _, d in gen3.arm.calls_named("SetServoingMode")] == [2]  # SINGLE_LEVEL
    assert gen3.control_rate_hz == 40.0
    assert gen3.fault is None


def test_feedback_in_soa_units_and_frames_matches_the_arm(gen3):
    state = gen3.read_state()
    twin = gen3.arm.twin
    np.testing.assert_allclose(state.p_tcp, twin.tcp_position(), atol=1e-6)
    q_twin = twin.tcp_quaternion()
    assert abs(float(np.dot(state.quat_tcp, q_twin))) == pytest.approx(1.0, abs=1e-9)
    wrapped = (state.q - twin.joint_positions() + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(wrapped, 0.0, atol=1e-6)  # deg -> rad, same joint angles
    assert state.gripper_opening == pytest.approx(0.085, abs=1e-3)  # open
    assert state.grasp_phase is GraspPhase.IDLE
    # Feedback comes on its own thread (>= 100 Hz by configuration), without the loop.
    n0 = gen3.feedback_frames
    assert wait_until(lambda: gen3.feedback_frames > n0 + 5, 2.0)
    assert gen3.read_state().t > state.t
    with pytest.raises(ValueError, match="feedback_rate_hz"):
        Gen3Config(feedback_rate_hz=50.0)


def test_linear_command_in_m_s_base_frame_moves_the_arm_there(gen3):
    p0 = gen3.read_state().p_tcp
    states = drive(gen3, (0.0, 0.04, 0.0), 1.0)
    sent = twists(gen3)
    assert sent and all(frame == 3 for _, _, frame in sent)  # CARTESIAN_REFERENCE_FRAME_BASE
    assert sent[0][0] == pytest.approx((0.0, 0.04, 0.0))
    moved = gen3.read_state().p_tcp - p0
    assert 0.01 < moved[1] < 0.05  # up to a second at 0.04 m/s, along base y only
    assert abs(moved[0]) < 0.1 * moved[1] and abs(moved[2]) < 0.1 * moved[1]
    assert max(s.v_tcp_base[1] for s in states) == pytest.approx(0.04, rel=0.1)


def test_orientation_is_held_by_a_small_correction_in_deg_s(gen3):
    hold = gen3.read_state().quat_tcp
    # Push the arm 6 degrees off about z (the lab's side: a disturbance).
    with gen3.arm._lock:
        ref = gen3.arm.twin.controller.quat_ref
        turn = np.empty(4)
        mujoco.mju_axisAngle2Quat(turn, np.array([0.0, 0.0, 1.0]), math.radians(6.0))
        out = np.empty(4)
        mujoco.mju_mulQuat(out, turn, ref)
        ref[:] = out

    def error_deg() -> float:
        return math.degrees(np.linalg.norm(rotation_vector(hold, gen3.read_state().quat_tcp)))

    assert wait_until(lambda: error_deg() > 5.5, 5.0)  # the arm has followed the push
    err0 = error_deg()
    drive(gen3, (0.0, 0.02, 0.0), 1.5)
    first = twists(gen3)[0][1]
    # The correction is about gain x error in deg/s (~ -12 deg/s about z), not rad/s.
    assert first[2] == pytest.approx(-2.0 * err0, rel=0.25)
    assert max(math.dist(a, (0, 0, 0)) for _, a, _ in twists(gen3)) <= 20.0 + 1e-9
    err1 = math.degrees(np.linalg.norm(rotation_vector(hold, gen3.read_state().quat_tcp)))
    assert err1 < 1.5


def test_speed_is_clamped_far_below_the_arms_limits(gen3):
    sent = gen3.command_velocity(np.array([0.0, 3.0, 0.0]), PERIOD_S)
    assert np.linalg.norm(sent) == pytest.approx(0.25)
    assert gen3.command_velocity(np.array([math.nan, 0.0, 0.0]), PERIOD_S).tolist() == [0, 0, 0]
    drive(gen3, (0.0, 0.0, 0.9), 0.2)
    linear = [math.dist(v, (0, 0, 0)) for v, _, _ in twists(gen3)]
    assert linear and max(linear) <= 0.25 + 1e-9
    with pytest.raises(ValueError, match="v_max_m_s"):
        Gen3Config(v_max_m_s=0.45)


def test_the_workspace_box_brakes_on_the_measured_tcp(gen3):
    lo_x = gen3.config.workspace.lo[0]
    states = drive(gen3, (-0.1, 0.0, 0.0), 1.6)
    xs = [s.p_tcp[0] for s in states]
    assert xs[0] - lo_x > 0.03
    assert min(xs) >= lo_x - 0.001  # stops on the face, never through it
    assert xs[-1] - lo_x < 0.004


def test_a_zero_command_sends_one_stop_not_a_stream_of_zero_twists(gen3):
    drive(gen3, (0.03, 0.0, 0.0), 0.3)
    n_twists = len(twists(gen3))
    stops0 = len(gen3.arm.calls_named("Stop"))
    drive(gen3, (0.0, 0.0, 0.0), 0.5)
    assert len(gen3.arm.calls_named("Stop")) - stops0 == 1
    assert len(twists(gen3)) == n_twists  # no zero twists
    assert all(math.dist(v, (0, 0, 0)) > 0 for v, _, _ in twists(gen3))


def test_watchdog_stops_the_arm_when_the_loop_goes_quiet(gen3):
    drive(gen3, (0.0, -0.03, 0.0), 0.3)
    t_last = time.monotonic()
    gen3.command_velocity(np.array([0.0, -0.03, 0.0]), PERIOD_S)  # the loop's last command
    assert gen3.arm.moving_twist.linear != (0.0, 0.0, 0.0)
    assert wait_until(lambda: gen3.arm.moving_twist.linear == (0.0, 0.0, 0.0), 2.0)
    stop_t = gen3.arm.calls_named("Stop")[-1][0]
    assert stop_t - t_last >= gen3.config.command_timeout_s  # not before the timeout
    assert gen3.watchdog_stops >= 1
    assert gen3.fault is None  # a quiet loop is not a fault


def test_gripper_commands_are_rate_limited_and_deadbanded(gen3):
    n0 = len(gen3.arm.calls_named("SendGripperCommand"))
    end = time.monotonic() + 1.0
    target = 0.0
    while time.monotonic() < end:  # a target changing at 200 Hz
        target = min(1.0, target + 0.005)
        gen3.set_gripper(target)
        time.sleep(0.005)
    time.sleep(0.15)
    sent = gen3.arm.calls_named("SendGripperCommand")[n0:]
    assert 5 <= len(sent) <= 11
    gaps = np.diff([t for t, _, _ in sent])
    assert gaps.min() >= 0.1 - 0.005
    assert abs(sent[-1][2] - target) <= gen3.config.gripper_deadband  # it follows the target
    # Jitter inside the deadband sends nothing more.
    n1 = len(gen3.arm.calls_named("SendGripperCommand"))
    for i in range(40):
        gen3.set_gripper(target - 0.01 * (i % 2))
        time.sleep(0.01)
    assert len(gen3.arm.calls_named("SendGripperCommand")) == n1
    with pytest.raises(ValueError):
        gen3.set_gripper(1.5)


def test_an_arm_fault_stops_it_and_only_an_explicit_clear_resumes(gen3):
    drive(gen3, (0.03, 0.0, 0.0), 0.3)
    gen3.arm.inject_fault(bank_a=1 << 5)
    assert wait_until(lambda: gen3.fault is not None, 1.0)
    assert "ARMSTATE_IN_FAULT" in gen3.fault and "Clear robot faults" in gen3.fault
    n = len(twists(gen3))
    out = drive(gen3, (0.03, 0.0, 0.0), 0.3)
    assert out and len(twists(gen3)) == n  # nothing sent while in fault
    assert gen3.command_velocity(np.array([0.03, 0, 0]), PERIOD_S).tolist() == [0, 0, 0]
    time.sleep(0.3)
    assert gen3.fault is not None  # never cleared silently
    assert gen3.arm.calls_named("ClearFaults") == []
    gen3.clear_faults()
    assert wait_until(lambda: gen3.fault is None, 1.0)
    assert len(gen3.arm.calls_named("ClearFaults")) == 1
    drive(gen3, (0.03, 0.0, 0.0), 0.2)
    assert len(twists(gen3)) > n
    time.sleep(0.1)
    assert gen3.fault is None


def test_emergency_stop_latches_the_arms_e_stop_until_cleared(gen3):
    drive(gen3, (0.03, 0.0, 0.0), 0.2)
    gen3.emergency_stop()
    assert wait_until(lambda: len(gen3.arm.calls_named("ApplyEmergencyStop")) == 1, 1.0)
    assert "emergency stop" in (gen3.fault or "")
    assert gen3.arm.moving_twist.linear == (0.0, 0.0, 0.0)
    time.sleep(0.1)
    assert gen3.fault is not None
    gen3.clear_faults()
    assert wait_until(lambda: gen3.fault is None, 1.0)
    time.sleep(0.1)  # the arm's feedback, after the clear, shows servoing-ready
    assert gen3.fault is None


def test_stale_feedback_holds_the_arm_and_lost_feedback_is_a_fault():
    config = Gen3Config(command_timeout_s=0.3, feedback_timeout_s=0.1, feedback_lost_s=2.0)
    robot = EmulatedGen3(config)
    robot.connect()
    try:
        robot.reset("cylinder", "far")
        drive(robot, (0.03, 0.0, 0.0), 0.2)
        robot.arm.feedback_delay_s = 0.4  # frames 0.4-0.8 s old: stale, not lost
        time.sleep(0.5)
        assert robot.command_velocity(np.array([0.03, 0, 0]), PERIOD_S).tolist() == [0, 0, 0]
        assert robot.stale_feedback_ticks >= 1
        assert wait_until(lambda: robot.arm.moving_twist.linear == (0.0, 0.0, 0.0), 1.0)
        assert robot.fault is None
        robot.arm.feedback_delay_s = 3.0
        time.sleep(2.5)
        robot.command_velocity(np.zeros(3), PERIOD_S)
        assert "no feedback" in (robot.fault or "")
    finally:
        robot.arm.feedback_delay_s = 0.0
        robot.disconnect()


def test_connection_lost_mid_trial_stops_and_says_so(gen3):
    drive(gen3, (0.03, 0.0, 0.0), 0.2)
    gen3.arm.drop_connection()
    assert wait_until(lambda: gen3.fault is not None, 1.0)
    assert "lost" in gen3.fault and "restart the service" in gen3.fault
    assert gen3.command_velocity(np.array([0.03, 0, 0]), PERIOD_S).tolist() == [0, 0, 0]
    assert gen3.arm.moving_twist.linear == (0.0, 0.0, 0.0)
    with pytest.raises(RobotError, match="connection"):
        gen3.clear_faults()


def test_grasp_moves_forward_closes_and_judges_by_the_gripper(gen3):
    # Nothing in reach of the start pose: the fingers close fully, so the grasp fails.
    p0 = gen3.read_state().p_tcp
    assert gen3.start_grasp()
    assert not gen3.start_grasp()
    phases = []
    end = time.monotonic() + 15.0
    while time.monotonic() < end and not gen3.read_state().grasp_phase.finished:
        state = gen3.read_state()
        if not phases or phases[-1] is not state.grasp_phase:
            phases.append(state.grasp_phase)
        sent = gen3.command_velocity(np.array([0.0, 0.05, 0.0]), PERIOD_S)  # ignored
        assert abs(sent[1]) < 1e-3  # the grasp's command, never the user's
        time.sleep(PERIOD_S)
    state = gen3.read_state()
    assert phases == [GraspPhase.APPROACH, GraspPhase.CLOSE, GraspPhase.LIFT]
    assert state.grasp_phase is GraspPhase.FAILED and state.grasp_succeeded is False
    assert state.gripper_opening < 0.01  # fully closed: nothing between the fingers
    assert state.p_tcp[0] - p0[0] == pytest.approx(0.05, abs=0.01)  # forward ~5 cm
    assert state.p_tcp[2] - p0[2] == pytest.approx(0.05, abs=0.01)  # then lifted
    assert [d for _, _, d in gen3.arm.calls_named("SendGripperCommand")][-1] == 1.0


def drive_to(robot: EmulatedGen3, goal: np.ndarray, timeout_s: float = 20.0) -> float:
    """The loop's side: steer the TCP to ``goal`` (base, m) at 40 Hz; the distance left."""
    end = time.monotonic() + timeout_s
    dist = math.inf
    while time.monotonic() < end:
        err = goal - robot.read_state().p_tcp
        dist = float(np.linalg.norm(err))
        if dist < 5e-4:
            break
        robot.command_velocity(err / dist * min(0.1, 3.0 * dist), PERIOD_S)
        time.sleep(PERIOD_S)
    robot.command_velocity(np.zeros(3), PERIOD_S)
    return dist


def run_grasp(robot: EmulatedGen3, during_lift: Callable[[], None] | None = None) -> list:
    """Start the grasp and give the loop's zero commands until it ends; the phases seen."""
    assert robot.start_grasp()
    phases: list[GraspPhase] = []
    end = time.monotonic() + 15.0
    while time.monotonic() < end and not robot.read_state().grasp_phase.finished:
        phase = robot.read_state().grasp_phase
        if not phases or phases[-1] is not phase:
            phases.append(phase)
            if phase is GraspPhase.LIFT and during_lift is not None:
                during_lift()
        robot.command_velocity(np.zeros(3), PERIOD_S)
        time.sleep(PERIOD_S)
    return phases


@pytest.mark.parametrize(("task", "goal"), [("cylinder", "far"), ("golf_ball", "near")])
def test_grasp_from_the_pre_grasp_pose_is_judged_by_where_the_gripper_stopped(
    gen3: EmulatedGen3, task: str, goal: str
):
    # The emulator's gripper under the twin's physics: closed on the object it stops short
    # of closed, and the driver's verdict from that position is what happened to the object.
    gen3.reset(task, goal)
    assert drive_to(gen3, tasks.goal_position(task, goal)) < 1e-3
    time.sleep(0.3)  # settle: the grasp starts from rest, as after a participant's stop
    twin = gen3.arm.twin
    obj_z = float(twin.object_position()[2])
    p0 = gen3.read_state().p_tcp
    phases = run_grasp(gen3)
    state = gen3.read_state()
    assert phases == [GraspPhase.APPROACH, GraspPhase.CLOSE, GraspPhase.LIFT]
    assert state.p_tcp[0] - p0[0] == pytest.approx(tasks.APPROACH_DISTANCE_M, abs=0.01)
    assert state.p_tcp[2] - p0[2] == pytest.approx(tasks.LIFT_HEIGHT_M, abs=0.01)
    lifted = float(twin.object_position()[2]) - obj_z > 0.03
    assert state.grasp_succeeded is lifted  # the verdict is what happened to the object
    if task == "cylinder":  # a parallel pinch on the cylinder holds
        assert lifted and state.grasp_phase is GraspPhase.SUCCEEDED
    if lifted:  # stopped on the object: the opening the driver reports is its width
        width = 2 * tasks.get_task(task).object.size_m[0]
        assert state.gripper_opening == pytest.approx(width, abs=0.006)
    assert [d for _, _, d in gen3.arm.calls_named("SendGripperCommand")][-1] == 1.0


def test_an_object_that_slips_out_during_the_lift_is_a_failed_grasp(gen3: EmulatedGen3):
    # Closed on the cylinder (the verdict so far: held); then it is gone from between the
    # fingers on the way up: they close fully, and the grasp fails.
    gen3.reset("cylinder", "far")
    assert drive_to(gen3, tasks.goal_position("cylinder", "far")) < 1e-3
    twin = gen3.arm.twin
    closed_on: list[float] = []

    def take_the_object_away() -> None:
        closed_on.append(gen3.read_state().gripper_opening)
        with gen3.arm._lock:  # the physics thread's lock: between two steps
            m, d = twin.model, twin.data
            body = m.body(scene.OBJECT_BODY).id
            qpos = m.jnt_qposadr[m.body_jntadr[body]]
            d.qpos[qpos : qpos + 3] += np.array([0.0, 0.3, 0.0])
            d.qvel[m.jnt_dofadr[m.body_jntadr[body]] :][:6] = 0.0

    phases = run_grasp(gen3, during_lift=take_the_object_away)
    state = gen3.read_state()
    assert phases == [GraspPhase.APPROACH, GraspPhase.CLOSE, GraspPhase.LIFT]
    assert closed_on and closed_on[0] > 0.05  # it had stopped on the 7.5 cm cylinder
    assert state.grasp_phase is GraspPhase.FAILED and state.grasp_succeeded is False
    assert state.gripper_opening < 0.01


def test_missing_kortex_api_gives_one_clear_message(monkeypatch):
    monkeypatch.setitem(sys.modules, "kortex_api", None)  # absent, even where installed
    robot = Gen3Robot()
    with pytest.raises(RobotError, match=r"kortex_api.*protobuf==3\.20.*--no-deps") as err:
        robot.connect()
    assert "\n" not in str(err.value)
    assert not robot.connected
