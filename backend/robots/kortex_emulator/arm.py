"""An emulated Kinova Gen3 behind duck-typed Kortex clients, backed by the MuJoCo twin.

It behaves like the arm's API where the driver can go wrong:

- units and frames: twists in m/s and **deg/s**, in the base or the tool frame;
  feedback in m, deg and deg/s, tool orientation as Kortex Euler angles of the
  Kinova tool frame (z out of the flange), joints in [0, 360) deg, the gripper in
  0-100 %;
- twists are taken up at 40 Hz, each after a configurable latency; a twist runs
  until the next one or ``Stop`` (``duration`` 0), the newest one wins;
- twists are refused unless single-level servoing is set, while a fault is
  latched, and beyond the arm's hard limits (0.5 m/s, 100 deg/s);
- ``ApplyEmergencyStop`` latches a fault (the arm stops) until ``ClearFaults``;
  ``inject_fault`` raises any other fault;
- ``drop_connection`` cuts every router (their error callbacks are called and
  every later call raises);
- feedback is published at its own rate; ``RefreshFeedback`` returns the newest.

Physics runs on its own thread in real time (500 Hz steps of the twin). The
scene (which object, where) is the lab's business on a real arm: here
``reset_scene`` sets it and puts the arm at the start pose.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from backend.robots.kortex_emulator.messages import (
    Base_pb2,
    Common_pb2,
    Feedback,
    GripperCommand,
    Pose,
    ServoingModeInformation,
    TwistCommand,
)
from backend.robots.kortex_frames import R_TOOL_TCP, tcp_matrix_to_tool_pose
from sim.twin import Twin

log = logging.getLogger(__name__)

#: The fault bank bit an emergency stop sets in ``fault_bank_a`` (the emulator's choice).
ESTOP_FAULT_BIT = 1 << 0
#: The arm's own limits for high-level twists.
HARD_LINEAR_LIMIT_M_S = 0.5
HARD_ANGULAR_LIMIT_DEG_S = 100.0


class KortexError(RuntimeError):
    """What the emulated arm raises where ``kortex_api`` raises ``KServerException``."""


@dataclass(frozen=True)
class EmulatorConfig:
    """How the emulated arm behaves: rates (Hz), latency (s), credentials."""

    twist_rate_hz: float = 40.0
    twist_latency_s: float = 0.01
    feedback_rate_hz: float = 500.0
    timestep_s: float = 0.002
    username: str = "admin"
    password: str = "admin"


@dataclass(frozen=True, slots=True)
class _Twist:
    """A twist in the base frame: linear (m/s), angular (deg/s)."""

    linear: tuple[float, float, float]
    angular_deg_s: tuple[float, float, float]


_ZERO_TWIST = _Twist((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


class EmulatedArm:
    """The Gen3 + 2F-85 as its Kortex API sees it (start with ``start()``)."""

    def __init__(self, config: EmulatorConfig | None = None) -> None:
        self.config = config or EmulatorConfig()
        self.twin = Twin(timestep=self.config.timestep_s)
        self._lock = threading.RLock()
        self._servoing_mode = Base_pb2.SERVOING_MODE_UNSPECIFIED
        self._fault_bank_a = 0
        self._fault_bank_b = 0
        self._pending: deque[tuple[float, _Twist]] = deque(maxlen=64)
        self._active = _ZERO_TWIST
        self._connected = True
        self._error_callbacks: list[Callable[[Exception], None]] = []
        self._feedback: tuple[Any, ...] | None = None
        self._open_opening = self.twin.gripper_opening()
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._t0 = time.monotonic()
        #: How long ``RefreshFeedback`` takes to answer (s): a slow or congested network.
        self.feedback_delay_s = 0.0
        #: Every call the clients made, as (monotonic time s, name, detail): for tests.
        self.calls: list[tuple[float, str, Any]] = []
        self.sessions: list[Any] = []
        self._publish_feedback()

    # --- the lab's side -------------------------------------------------------------------

    def start(self) -> EmulatedArm:
        """Start the physics thread (real time)."""
        if self._thread is None:
            self._running.set()
            self._thread = threading.Thread(target=self._run, name="kortex-emulator", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop the physics thread."""
        self._running.clear()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    def reset_scene(self, task: str, goal: str) -> None:
        """Place ``task``'s object for ``goal`` and put the arm at the start pose, at rest."""
        with self._lock:
            self.twin.reset(task, goal)
            self._active = _ZERO_TWIST
            self._pending.clear()
            self._open_opening = self.twin.gripper_opening()
            self._publish_feedback()

    def inject_fault(self, bank_a: int = 1 << 3, bank_b: int = 0) -> None:
        """Raise a fault (bits of ``fault_bank_a/b``): the arm stops and refuses twists."""
        with self._lock:
            self._fault_bank_a |= bank_a
            self._fault_bank_b |= bank_b
            self._active = _ZERO_TWIST
            self._pending.clear()
            self._publish_feedback()

    def drop_connection(self) -> None:
        """Cut the connection: routers' error callbacks run, every later call raises.

        The arm itself does what a Gen3 does when its session's connection goes
        silent: it stops.
        """
        with self._lock:
            self._connected = False
            self._active = _ZERO_TWIST
            self._pending.clear()
            callbacks = list(self._error_callbacks)
        for callback in callbacks:
            callback(KortexError("connection to the arm lost (emulated)"))

    @property
    def moving_twist(self) -> _Twist:
        """The twist the arm is executing now (base frame)."""
        return self._active

    def calls_named(self, name: str) -> list[tuple[float, str, Any]]:
        """The recorded calls of one kind."""
        return [c for c in list(self.calls) if c[1] == name]

    # --- called by the clients -------------------------------------------------------------

    def add_error_callback(self, callback: Callable[[Exception], None] | None) -> None:
        if callback is not None:
            self._error_callbacks.append(callback)

    def check_connection(self, call: str) -> None:
        if not self._connected:
            raise KortexError(f"{call}: no connection to the arm")

    def _record(self, name: str, detail: Any = None) -> None:
        self.calls.append((time.monotonic(), name, detail))

    def set_servoing_mode(self, info: Any) -> None:
        self.check_connection("SetServoingMode")
        if not isinstance(info, ServoingModeInformation):
            raise TypeError(f"SetServoingMode takes ServoingModeInformation, got {info!r}")
        with self._lock:
            self._record("SetServoingMode", info.servoing_mode)
            self._servoing_mode = info.servoing_mode

    def send_twist(self, command: Any) -> None:
        self.check_connection("SendTwistCommand")
        if not isinstance(command, TwistCommand):
            raise TypeError(f"SendTwistCommand takes TwistCommand, got {command!r}")
        tw = command.twist
        linear = np.array([tw.linear_x, tw.linear_y, tw.linear_z])
        angular = np.array([tw.angular_x, tw.angular_y, tw.angular_z])
        with self._lock:
            self._record(
                "SendTwistCommand", (tuple(linear), tuple(angular), command.reference_frame)
            )
            if self._servoing_mode != Base_pb2.SINGLE_LEVEL_SERVOING:
                raise KortexError("SendTwistCommand: the arm is not in single-level servoing")
            if self._fault_bank_a or self._fault_bank_b:
                raise KortexError("SendTwistCommand: the arm is in fault; clear the faults first")
            if command.duration != 0:
                raise KortexError("SendTwistCommand: the emulator runs twists with duration 0 only")
            if np.linalg.norm(linear) > HARD_LINEAR_LIMIT_M_S or (
                np.linalg.norm(angular) > HARD_ANGULAR_LIMIT_DEG_S
            ):
                raise KortexError(
                    f"SendTwistCommand: twist beyond the arm's limits "
                    f"({HARD_LINEAR_LIMIT_M_S} m/s, {HARD_ANGULAR_LIMIT_DEG_S} deg/s)"
                )
            frame = command.reference_frame
            if frame == Base_pb2.CARTESIAN_REFERENCE_FRAME_BASE:
                pass
            elif frame == Base_pb2.CARTESIAN_REFERENCE_FRAME_TOOL:
                r_base_tool = self.twin.tcp_rotation() @ R_TOOL_TCP.T
                linear, angular = r_base_tool @ linear, r_base_tool @ angular
            else:
                raise KortexError(f"SendTwistCommand: reference frame {frame} not emulated")
            twist = _Twist(
                (float(linear[0]), float(linear[1]), float(linear[2])),
                (float(angular[0]), float(angular[1]), float(angular[2])),
            )
            self._pending.append((time.monotonic(), twist))

    def stop(self) -> None:
        self.check_connection("Stop")
        with self._lock:
            self._record("Stop")
            self._pending.clear()
            self._active = _ZERO_TWIST

    def apply_emergency_stop(self) -> None:
        self.check_connection("ApplyEmergencyStop")
        with self._lock:
            self._record("ApplyEmergencyStop")
            self._fault_bank_a |= ESTOP_FAULT_BIT
            self._pending.clear()
            self._active = _ZERO_TWIST
            self._publish_feedback()

    def clear_faults(self) -> None:
        self.check_connection("ClearFaults")
        with self._lock:
            self._record("ClearFaults")
            self._fault_bank_a = self._fault_bank_b = 0
            self._publish_feedback()

    def send_gripper(self, command: Any) -> None:
        self.check_connection("SendGripperCommand")
        if not isinstance(command, GripperCommand):
            raise TypeError(f"SendGripperCommand takes GripperCommand, got {command!r}")
        if command.mode != Base_pb2.GRIPPER_POSITION:
            raise KortexError("SendGripperCommand: the emulator supports GRIPPER_POSITION only")
        if len(command.gripper.finger) != 1:
            raise KortexError("SendGripperCommand: the 2F-85 takes exactly one finger value")
        value = command.gripper.finger[0].value
        if not 0.0 <= value <= 1.0:
            raise KortexError(f"SendGripperCommand: finger value {value} outside 0..1")
        with self._lock:
            self._record("SendGripperCommand", value)
            self.twin.command_gripper(value)

    def measured_pose(self) -> Any:
        self.check_connection("GetMeasuredCartesianPose")
        fb = self.refresh_feedback()
        b = fb.base
        return Pose(
            x=b.tool_pose_x,
            y=b.tool_pose_y,
            z=b.tool_pose_z,
            theta_x=b.tool_pose_theta_x,
            theta_y=b.tool_pose_theta_y,
            theta_z=b.tool_pose_theta_z,
        )

    def refresh_feedback(self) -> Any:
        self.check_connection("RefreshFeedback")
        if self.feedback_delay_s > 0:
            time.sleep(self.feedback_delay_s)
        snap = self._feedback
        assert snap is not None
        pose, theta, v_lin, w_deg, q_deg, dq_deg, grip, state, bank_a, bank_b = snap
        fb = Feedback()
        b = fb.base
        b.tool_pose_x, b.tool_pose_y, b.tool_pose_z = pose
        b.tool_pose_theta_x, b.tool_pose_theta_y, b.tool_pose_theta_z = theta
        b.tool_twist_linear_x, b.tool_twist_linear_y, b.tool_twist_linear_z = v_lin
        b.tool_twist_angular_x, b.tool_twist_angular_y, b.tool_twist_angular_z = w_deg
        b.active_state = state
        b.fault_bank_a, b.fault_bank_b = bank_a, bank_b
        for qi, dqi in zip(q_deg, dq_deg, strict=True):
            act = fb.actuators.add()
            act.position, act.velocity = qi, dqi
        fb.interconnect.gripper_feedback.motor.add().position = grip
        return fb

    # --- physics --------------------------------------------------------------------------

    def _publish_feedback(self) -> None:
        """Snapshot the twin in Kortex's units (called with the lock held)."""
        twin = self.twin
        p = twin.tcp_position()
        theta = tcp_matrix_to_tool_pose(twin.tcp_rotation())
        v = twin.tcp_velocity()
        q_deg = [math.degrees(x) % 360.0 for x in twin.joint_positions().tolist()]
        dq_deg = [math.degrees(x) for x in twin.joint_velocities().tolist()]
        closed = (self._open_opening - twin.gripper_opening()) / self._open_opening
        grip = 100.0 * min(1.0, max(0.0, closed))
        faulted = bool(self._fault_bank_a or self._fault_bank_b)
        state = Common_pb2.ARMSTATE_IN_FAULT if faulted else Common_pb2.ARMSTATE_SERVOING_READY
        self._feedback = (
            tuple(p.tolist()),
            theta,
            tuple(v.tolist()),
            self._active.angular_deg_s,  # the executed twist's angular part (deg/s)
            q_deg,
            dq_deg,
            grip,
            state,
            self._fault_bank_a,
            self._fault_bank_b,
        )

    def _take_twist(self, now: float) -> None:
        """The 40 Hz twist processing: the newest twist old enough replaces the active one."""
        latency = self.config.twist_latency_s
        chosen = None
        while self._pending and self._pending[0][0] + latency <= now:
            chosen = self._pending.popleft()[1]
        if chosen is not None:
            self._active = chosen

    def _physics_step(self, dt: float) -> None:
        twist = self._active
        wx, wy, wz = twist.angular_deg_s
        if wx or wy or wz:
            w = np.radians([wx, wy, wz])
            angle = float(np.linalg.norm(w)) * dt
            dq = np.empty(4)
            mujoco.mju_axisAngle2Quat(dq, w / np.linalg.norm(w), angle)
            quat_ref = self.twin.controller.quat_ref
            out = np.empty(4)
            mujoco.mju_mulQuat(out, dq, quat_ref)
            quat_ref[:] = out / np.linalg.norm(out)
        self.twin.step(np.array(twist.linear), dt)

    def _run(self) -> None:
        dt = self.config.timestep_s
        twist_period = 1.0 / self.config.twist_rate_hz
        feedback_period = 1.0 / self.config.feedback_rate_hz
        start = time.monotonic()
        steps = 0
        next_twist = start
        next_feedback = start
        while self._running.is_set():
            now = time.monotonic()
            due = int((now - start) / dt)
            if due <= steps:
                time.sleep(max(0.0, start + (steps + 1) * dt - now))
                continue
            if due - steps > 50:  # more than 100 ms behind: do not replay, skip ahead
                steps = due - 1
            with self._lock:
                while steps < due:
                    if now >= next_twist:
                        self._take_twist(now)
                        next_twist += twist_period * max(
                            1, math.floor((now - next_twist) / twist_period) + 1
                        )
                    self._physics_step(dt)
                    steps += 1
                if now >= next_feedback:
                    self._publish_feedback()
                    next_feedback = now + feedback_period
