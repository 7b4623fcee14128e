"""The Kortex emulator honours the real API where a driver can go wrong."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.control.service import wait_until
from backend.robots.kortex_emulator import EmulatedArm, EmulatorConfig, KortexError, kortex_api
from backend.robots.kortex_emulator.messages import Base_pb2, BaseCyclic_pb2, Session_pb2
from backend.robots.kortex_frames import (
    euler_xyz_deg_to_matrix,
    matrix_to_euler_xyz_deg,
    tcp_matrix_to_tool_pose,
    tool_pose_to_tcp_quat,
)


def test_messages_have_slots_so_a_misspelt_field_raises():
    cmd = Base_pb2.TwistCommand()
    cmd.twist.linear_x = 0.1
    with pytest.raises(AttributeError, match="linear_X"):
        cmd.twist.linear_X = 0.1
    with pytest.raises(AttributeError):
        cmd.twist = Base_pb2.Twist()  # a message field cannot be assigned, as in protobuf
    with pytest.raises(TypeError):
        cmd.twist.angular_z = "5"
    fb = BaseCyclic_pb2.Feedback()
    with pytest.raises(AttributeError):
        _ = fb.interconnect.oneof_tool_feedback  # a oneof's name is not a field
    assert fb.interconnect.gripper_feedback.motor.add().position == 0.0
    assert not hasattr(Base_pb2.Finger(), "__dict__")


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-179.0, 179.0),
    st.floats(-89.0, 89.0),
    st.floats(-179.0, 179.0),
)
def test_tool_pose_euler_angles_round_trip(tx: float, ty: float, tz: float):
    r = euler_xyz_deg_to_matrix(tx, ty, tz)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    back = matrix_to_euler_xyz_deg(r)
    np.testing.assert_allclose(euler_xyz_deg_to_matrix(*back), r, atol=1e-9)


def test_the_twins_start_orientation_is_kinovas_forward_pose():
    # Fingers forward (SoA's identity TCP orientation) = tool z along base x = (90, 0, 90).
    np.testing.assert_allclose(tcp_matrix_to_tool_pose(np.eye(3)), (90.0, 0.0, 90.0), atol=1e-9)
    quat = tool_pose_to_tcp_quat(90.0, 0.0, 90.0)
    assert abs(quat[0]) == pytest.approx(1.0)
    tool_z = euler_xyz_deg_to_matrix(90.0, 0.0, 90.0)[:, 2]
    np.testing.assert_allclose(tool_z, (1.0, 0.0, 0.0), atol=1e-12)


@pytest.fixture
def arm() -> Iterator[EmulatedArm]:
    a = EmulatedArm(EmulatorConfig(twist_latency_s=0.05)).start()
    yield a
    a.close()


def connect(arm: EmulatedArm):
    api = kortex_api(arm)
    transport = api.TCPTransport()
    router = api.RouterClient(transport, lambda exc: None)
    transport.connect("192.168.1.10", 10000)
    info = Session_pb2.CreateSessionInfo()
    info.username, info.password = "admin", "admin"
    info.session_inactivity_timeout, info.connection_inactivity_timeout = 60000, 2000
    api.SessionManager(router).CreateSession(info)
    base = api.BaseClient(router)
    udp = api.UDPTransport()
    udp_router = api.RouterClient(udp, None)
    udp.connect("192.168.1.10", 10001)
    return base, api.BaseCyclicClient(udp_router)


def twist(linear=(0.0, 0.0, 0.0), angular=(0.0, 0.0, 0.0), frame=None):
    cmd = Base_pb2.TwistCommand()
    cmd.reference_frame = Base_pb2.CARTESIAN_REFERENCE_FRAME_BASE if frame is None else frame
    t = cmd.twist
    t.linear_x, t.linear_y, t.linear_z = linear
    t.angular_x, t.angular_y, t.angular_z = angular
    return cmd


def single_level(base) -> None:
    info = Base_pb2.ServoingModeInformation()
    info.servoing_mode = Base_pb2.SINGLE_LEVEL_SERVOING
    base.SetServoingMode(info)


def test_sessions_need_the_credentials_and_the_right_ports(arm):
    api = kortex_api(arm)
    with pytest.raises(KortexError, match="10000"):
        api.TCPTransport().connect("192.168.1.10", 10001)
    transport = api.TCPTransport()
    router = api.RouterClient(transport)
    transport.connect("192.168.1.10", 10000)
    info = Session_pb2.CreateSessionInfo(username="admin", password="wrong")
    info.session_inactivity_timeout, info.connection_inactivity_timeout = 1, 1
    with pytest.raises(KortexError, match="password"):
        api.SessionManager(router).CreateSession(info)


def test_twists_need_single_level_servoing_and_respect_the_hard_limits(arm):
    base, _ = connect(arm)
    with pytest.raises(KortexError, match="single-level"):
        base.SendTwistCommand(twist((0.01, 0.0, 0.0)))
    single_level(base)
    with pytest.raises(KortexError, match="limits"):
        base.SendTwistCommand(twist((0.6, 0.0, 0.0)))
    with pytest.raises(KortexError, match="limits"):
        base.SendTwistCommand(twist(angular=(0.0, 0.0, 120.0)))
    with pytest.raises(TypeError):
        base.SendTwistCommand(Base_pb2.Twist())


def test_a_twist_runs_after_its_latency_until_stop_and_angular_is_deg_s(arm):
    base, cyclic = connect(arm)
    single_level(base)
    base.SendTwistCommand(twist((0.0, 0.0, 0.0), (0.0, 0.0, 10.0)))
    assert arm.moving_twist.angular_deg_s == (0.0, 0.0, 0.0)  # not before its latency
    assert wait_until(lambda: arm.moving_twist.angular_deg_s == (0.0, 0.0, 10.0), 2.0)
    theta0 = cyclic.RefreshFeedback().base.tool_pose_theta_z
    t0 = time.monotonic()
    time.sleep(0.5)
    base.Stop()
    elapsed = time.monotonic() - t0
    turned = cyclic.RefreshFeedback().base.tool_pose_theta_z - theta0
    assert arm.moving_twist.angular_deg_s == (0.0, 0.0, 0.0)
    # 10 deg/s for about half a second (a rad/s reading would turn 57 times as far).
    assert 1.0 < turned < 10.0 * elapsed + 1.0


def test_emergency_stop_latches_a_fault_until_clear_faults(arm):
    base, cyclic = connect(arm)
    single_level(base)
    base.ApplyEmergencyStop()
    fb = cyclic.RefreshFeedback().base
    assert fb.active_state == 4 and fb.fault_bank_a  # ARMSTATE_IN_FAULT
    with pytest.raises(KortexError, match="fault"):
        base.SendTwistCommand(twist((0.01, 0.0, 0.0)))
    base.ClearFaults()
    assert cyclic.RefreshFeedback().base.active_state == 7  # ARMSTATE_SERVOING_READY
    base.SendTwistCommand(twist((0.01, 0.0, 0.0)))


def test_a_dropped_connection_calls_the_routers_error_callback(arm):
    api = kortex_api(arm)
    errors: list[Exception] = []
    transport = api.TCPTransport()
    router = api.RouterClient(transport, errors.append)
    transport.connect("192.168.1.10", 10000)
    base = api.BaseClient(router)
    arm.drop_connection()
    assert len(errors) == 1
    with pytest.raises(KortexError, match="connection"):
        base.Stop()


def test_feedback_is_in_kortex_units(arm):
    _, cyclic = connect(arm)
    fb = cyclic.RefreshFeedback()
    assert len(fb.actuators) == 7
    assert all(0.0 <= a.position < 360.0 for a in fb.actuators)
    q_deg = [a.position for a in fb.actuators]
    q = arm.twin.joint_positions()
    np.testing.assert_allclose(np.degrees(q) % 360.0, q_deg, atol=1e-6)
    assert fb.interconnect.gripper_feedback.motor[0].position == pytest.approx(0.0, abs=0.5)
    b = fb.base
    np.testing.assert_allclose(
        (b.tool_pose_x, b.tool_pose_y, b.tool_pose_z), arm.twin.tcp_position(), atol=1e-6
    )
    assert (b.tool_pose_theta_x, b.tool_pose_theta_y, b.tool_pose_theta_z) == pytest.approx(
        (90.0, 0.0, 90.0), abs=0.1
    )
    assert math.isfinite(b.tool_twist_linear_x)
