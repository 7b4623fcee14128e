"""The Kinova Gen3 with its Robotiq 2F-85, through Kinova's Kortex API, as a ``Robot``.

Connection (as in Kinova's examples): a TCP router on port 10000 for ``BaseClient``
and a UDP router on port 10001 for ``BaseCyclicClient``, one session each with
inactivity timeouts, then single-level servoing.

Threads. The control loop's calls never wait on the network:

- ``command_velocity`` (the loop's thread, 40 Hz) applies the driver's limits,
  adds the orientation hold, and puts the result in a *latest-value slot* (one
  reference, replaced: a late command is overwritten, never replayed);
- the driver thread makes every blocking ``BaseClient`` call: it sends the
  slot's twist when it changes, ``Stop()`` once for a zero command, ``Stop()`` by
  itself when the loop has not refreshed the slot for ``command_timeout_s`` (the
  watchdog), the gripper's position when it changes (deadband, at most
  ``gripper_rate_hz``), the emergency stop and the explicit fault clearing;
- the feedback thread calls ``RefreshFeedback`` at ``feedback_rate_hz``
  (>= 100 Hz) and publishes a snapshot that ``read_state`` converts.

Units: Kortex twists are linear m/s and **angular deg/s** (base frame here);
feedback joints are deg (-> rad), the tool pose m and Euler deg (-> quaternion of
SoA Lab's TCP frame, see ``kortex_frames``), the gripper 0-100 % (-> opening m).

Faults: an exception from a call, a lost router (its error callback), a fault
bank bit, an arm state other than servoing-ready, or no feedback for
``feedback_lost_s`` stops the arm and sets ``fault`` (what happened and what
to do); nothing moves until the experimenter clears it. Feedback older than
``feedback_timeout_s`` (a host that held the feedback thread off) only holds
the arm still until fresh feedback arrives (``clear_faults``, the
panel's "Clear robot faults"). Faults are never cleared silently.

Names from Kinova's Kortex API reference and examples. Uncertain and marked
where used: the module holding ``ArmState`` (``Common_pb2``) and the reference
frame of ``tool_twist_linear_*`` (read as the base frame).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np

from backend.control.limits import Vec3, Workspace, brake_to_workspace3, clamp_speed3
from backend.robots.base import (
    FloatArray,
    GraspPhase,
    Robot,
    RobotError,
    RobotState,
    ScenePoses,
)
from backend.robots.kortex_frames import rotation_vector, tool_pose_to_tcp_quat
from sim import tasks
from sim.twin import Twin

log = logging.getLogger(__name__)

TCP_PORT = 10000
UDP_PORT = 10001
#: The arm's own limits for high-level twists; the driver stays well below them.
ARM_LINEAR_LIMIT_M_S = 0.5
ARM_ANGULAR_LIMIT_DEG_S = 100.0

KORTEX_MISSING = (
    "the Gen3 driver needs Kinova's kortex_api package, which is not on PyPI and is not "
    "installed: download Kinova's kortex_api wheel, then `uv pip install protobuf==3.20.3` "
    "and `uv pip install --no-deps kortex_api-<version>-py3-none-any.whl` "
    "(README, 'Running on the Gen3'); or run `--robot gen3-emulator` to try without the arm"
)


def load_kortex_api() -> SimpleNamespace:
    """Kinova's ``kortex_api``, gathered under the names the driver uses.

    Raises ``RobotError`` with one clear message when the package is not installed.
    """
    try:
        from kortex_api.autogen.client_stubs.BaseClientRpc import (  # noqa: PLC0415
            BaseClient,
        )
        from kortex_api.autogen.client_stubs.BaseCyclicClientRpc import (  # noqa: PLC0415
            BaseCyclicClient,
        )
        from kortex_api.autogen.messages import (  # noqa: PLC0415
            Base_pb2,
            BaseCyclic_pb2,
            Common_pb2,
            Session_pb2,
        )
        from kortex_api.RouterClient import (  # noqa: PLC0415
            RouterClient,
            RouterClientSendOptions,
        )
        from kortex_api.SessionManager import SessionManager  # noqa: PLC0415
        from kortex_api.TCPTransport import TCPTransport  # noqa: PLC0415
        from kortex_api.UDPTransport import UDPTransport  # noqa: PLC0415
    except ImportError as exc:
        raise RobotError(f"{KORTEX_MISSING} [{exc}]") from None
    return SimpleNamespace(
        Base_pb2=Base_pb2,
        BaseCyclic_pb2=BaseCyclic_pb2,
        Common_pb2=Common_pb2,
        Session_pb2=Session_pb2,
        TCPTransport=TCPTransport,
        UDPTransport=UDPTransport,
        RouterClient=RouterClient,
        RouterClientSendOptions=RouterClientSendOptions,
        SessionManager=SessionManager,
        BaseClient=BaseClient,
        BaseCyclicClient=BaseCyclicClient,
    )


def _default_workspace() -> Workspace:
    lo = tuple(float(c) for c in tasks.WORKSPACE_MIN)
    hi = tuple(float(c) for c in tasks.WORKSPACE_MAX)
    return Workspace(lo=(lo[0], lo[1], lo[2]), hi=(hi[0], hi[1], hi[2]))


@dataclass(frozen=True)
class Gen3Config:
    """The driver's settings. Speeds m/s and deg/s, times s, rates Hz, distances m.

    ``v_max_m_s`` is the driver's own ceiling (SoA Lab's ``v_max`` applies first,
    in the loop); it and ``w_max_deg_s`` must stay far below the arm's limits
    (0.5 m/s, 100 deg/s). ``workspace_brake_s`` is the box rule's time constant for
    this arm (``backend.control.limits.brake_to_workspace``): at least 4 x its lag
    (a 25 ms command period plus up to ~25 ms of processing).
    """

    address: str = "192.168.1.10"
    username: str = "admin"
    password: str = field(default="admin", repr=False)
    control_rate_hz: float = 40.0
    feedback_rate_hz: float = 200.0
    v_max_m_s: float = 0.25
    w_max_deg_s: float = 20.0
    orientation_gain_per_s: float = 2.0
    orientation_deadband_deg: float = 0.5
    command_timeout_s: float = 0.1
    #: Feedback older than this: the arm is sent no motion (held) until it is fresh again.
    feedback_timeout_s: float = 0.1
    #: Feedback older than this: a fault (the connection is as good as lost).
    feedback_lost_s: float = 1.0
    workspace: Workspace = field(default_factory=_default_workspace)
    workspace_brake_s: float = 0.2
    gripper_rate_hz: float = 10.0
    gripper_deadband: float = 0.02
    gripper_stroke_m: float = 0.085
    session_inactivity_timeout_ms: int = 60_000
    connection_inactivity_timeout_ms: int = 2_000
    approach_speed_m_s: float = 0.04
    grasp_gain_per_s: float = 4.0
    grasp_arrive_m: float = 0.002
    grasp_move_timeout_s: float = 3.0
    close_min_s: float = 0.4
    close_timeout_s: float = 3.0
    #: A gripper that stops below this (%) has an object between its fingers.
    closed_empty_percent: float = 95.0
    #: A gripper that closes further than this (%) during the lift has lost its object.
    slip_percent: float = 5.0
    hold_s: float = 0.3

    def __post_init__(self) -> None:
        checks = {
            "control_rate_hz": 0 < self.control_rate_hz <= 100,
            "feedback_rate_hz": 100 <= self.feedback_rate_hz <= 1000,
            "v_max_m_s": 0 < self.v_max_m_s <= 0.6 * ARM_LINEAR_LIMIT_M_S,
            "w_max_deg_s": 0 <= self.w_max_deg_s <= 0.5 * ARM_ANGULAR_LIMIT_DEG_S,
            "command_timeout_s": 0 < self.command_timeout_s <= 0.5,
            "feedback_timeout_s": 0 < self.feedback_timeout_s <= 0.5,
            "feedback_lost_s": self.feedback_timeout_s <= self.feedback_lost_s <= 5.0,
            "workspace_brake_s": self.workspace_brake_s > 0,
            "gripper_rate_hz": 0 < self.gripper_rate_hz <= 10,
            "gripper_deadband": 0 <= self.gripper_deadband < 0.5,
            "slip_percent": 0 < self.slip_percent < 50,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            values = ", ".join(f"{n}={getattr(self, n)!r}" for n in bad)
            raise ValueError(f"invalid Gen3 driver settings: {values}")


@dataclass(frozen=True, slots=True)
class _Command:
    """What the driver thread should make the arm do (the slot's content)."""

    t: float  # monotonic time the loop set it (s)
    linear: Vec3  # m/s, base frame
    angular_deg_s: Vec3  # deg/s, base frame


@dataclass(frozen=True, slots=True)
class _Measured:
    """One feedback frame, converted; ``t_asked`` is when it was requested (monotonic s)."""

    t_asked: float
    p: FloatArray
    quat: FloatArray
    q: FloatArray
    dq: FloatArray
    v: FloatArray
    gripper_percent: float
    active_state: int
    fault_bank_a: int
    fault_bank_b: int


_ZERO: Vec3 = (0.0, 0.0, 0.0)


class Gen3Robot(Robot):
    """A Kinova Gen3 + Robotiq 2F-85 over Kortex (see the module's docstring).

    ``api`` returns the ``kortex_api`` namespace (default: the installed package;
    the emulator passes its own). ``scene_setup(task, goal)``, when given, sets up
    a task's scene at ``reset`` (the emulator places the object and the arm); on a
    real arm the experimenter does, and the arm stays where it is.
    """

    name = "gen3"

    def __init__(
        self,
        config: Gen3Config | None = None,
        *,
        api: Callable[[], SimpleNamespace] = load_kortex_api,
        scene_setup: Callable[[str, str], None] | None = None,
        name: str = "gen3",
    ) -> None:
        super().__init__()
        self.config = config or Gen3Config()
        self.name = name
        self.control_rate_hz = self.config.control_rate_hz
        self._api_loader = api
        self._scene_setup = scene_setup
        self._api: SimpleNamespace | None = None
        self._base: Any = None
        self._cyclic: Any = None
        self._transports: list[Any] = []
        self._sessions: list[Any] = []
        self._arm_states: dict[int, str] = {}
        self._mirror: Twin | None = None
        self._t0 = time.monotonic()
        # The latest-value slot and what wakes the driver thread.
        self._slot: _Command | None = None
        self._wake = threading.Event()
        self._closing = threading.Event()
        self._threads: list[threading.Thread] = []
        self._measured: _Measured | None = None
        self._fault: str | None = None
        self._fault_lock = threading.Lock()
        self._connection_lost = False
        self._estop_requested = False
        self._clear_requested = False
        self._cleared_at = -math.inf
        self._gripper_target = 0.0
        # The orientation held through a trial (w, x, y, z), taken at its start.
        self._quat_hold: FloatArray | None = None
        # The grasp action (runs on the loop's thread, inside command_velocity).
        self._grasp_phase = GraspPhase.IDLE
        self._grasp_succeeded: bool | None = None
        self._grasp_target = np.zeros(3)
        self._phase_t = 0.0
        self._hold_t: float | None = None
        self._object_held = False
        self._held_percent = math.nan  # the gripper's position when it stopped on the object
        self._gripper_trace: deque[tuple[float, float]] = deque(maxlen=64)
        #: Counters for the panel and tests.
        self.watchdog_stops = 0
        self.twists_sent = 0
        self.stops_sent = 0
        self.gripper_commands_sent = 0
        self.feedback_frames = 0
        self.stale_feedback_ticks = 0

    # --- the interface's extras -----------------------------------------------------------

    @property
    def fault(self) -> str | None:
        """Why the arm may not move (what happened and what to do), or None."""
        return self._fault

    @property
    def arm_state(self) -> str | None:
        """The arm's reported state's name (e.g. ``ARMSTATE_SERVOING_READY``), if any feedback."""
        m = self._measured
        if m is None:
            return None
        return self._arm_states.get(m.active_state, str(m.active_state))

    def set_gripper(self, closed_fraction: float) -> None:
        """Ask for the gripper at ``closed_fraction`` (0 open ... 1 closed); never blocks.

        The driver thread sends it (``GripperCommand`` in position mode) only when it
        differs from the last value sent by more than ``gripper_deadband`` (or reaches
        fully open or closed), and at most ``gripper_rate_hz`` times a second.
        """
        if not 0.0 <= closed_fraction <= 1.0:
            raise ValueError(f"closed_fraction must be in [0, 1], got {closed_fraction!r}")
        self._gripper_target = float(closed_fraction)
        self._wake.set()

    def _raise_fault(self, reason: str) -> None:
        with self._fault_lock:
            if self._fault is None:
                self._fault = reason
                log.error("%s: %s", self.name, reason)
        self._wake.set()

    # --- connection -------------------------------------------------------------------------

    def _connect(self) -> None:
        cfg = self.config
        api = self._api_loader()
        self._api = api
        self._closing.clear()
        self._fault = None
        self._connection_lost = False
        try:
            tcp_router = self._open_router(api, api.TCPTransport(), TCP_PORT, "TCP")
            udp_router = self._open_router(api, api.UDPTransport(), UDP_PORT, "UDP")
            self._base = api.BaseClient(tcp_router)
            self._cyclic = api.BaseCyclicClient(udp_router)
            servo = api.Base_pb2.ServoingModeInformation()
            servo.servoing_mode = api.Base_pb2.SINGLE_LEVEL_SERVOING
            self._base.SetServoingMode(servo)
            self._base.Stop()  # whatever a previous client left running
            # ArmState: declared in Kortex's Common.proto (uncertain; see the module doc).
            self._arm_states = {
                getattr(api.Common_pb2, n): n
                for n in dir(api.Common_pb2)
                if n.startswith("ARMSTATE_")
            }
            self._ready_state = api.Common_pb2.ARMSTATE_SERVOING_READY
            self._measured = self._convert(time.monotonic(), self._cyclic.RefreshFeedback())
        except RobotError:
            self._close_sessions()
            raise
        except Exception as exc:
            self._close_sessions()
            raise RobotError(
                f"{self.name}: could not connect to the arm at {cfg.address} "
                f"({type(exc).__name__}: {exc}); check the address, the network cable, "
                "the user name and password (SOALAB_ROBOT_USERNAME / SOALAB_ROBOT_PASSWORD), "
                "and that the arm is on and not in fault"
            ) from exc
        self._mirror = Twin()
        self._slot = None
        self._threads = [
            threading.Thread(target=self._feedback_loop, name="gen3-feedback", daemon=True),
            threading.Thread(target=self._drive_loop, name="gen3-driver", daemon=True),
        ]
        for thread in self._threads:
            thread.start()
        log.info("%s: connected to %s (TCP %d, UDP %d)", self.name, cfg.address, TCP_PORT, UDP_PORT)

    def _open_router(self, api: SimpleNamespace, transport: Any, port: int, kind: str) -> Any:
        cfg = self.config
        router = api.RouterClient(transport, self._router_error(kind))
        transport.connect(cfg.address, port)
        self._transports.append(transport)
        info = api.Session_pb2.CreateSessionInfo()
        info.username = cfg.username
        info.password = cfg.password
        info.session_inactivity_timeout = cfg.session_inactivity_timeout_ms
        info.connection_inactivity_timeout = cfg.connection_inactivity_timeout_ms
        session = api.SessionManager(router)
        session.CreateSession(info)
        self._sessions.append(session)
        return router

    def _router_error(self, kind: str) -> Callable[[Any], None]:
        def on_error(exc: Any) -> None:  # the router's error callback (any thread)
            self._connection_lost = True
            self._raise_fault(
                f"lost the {kind} connection to the arm ({exc}); the arm stops by itself. "
                "Check the cable and the arm, then restart the service"
            )

        return on_error

    def _close_sessions(self) -> None:
        api = self._api
        for session in self._sessions:
            try:
                options = api.RouterClientSendOptions() if api is not None else None
                if options is not None:
                    options.timeout_ms = 1000
                session.CloseSession(options)
            except Exception as exc:  # closing after a lost connection
                log.warning("%s: closing a session: %s", self.name, exc)
        for transport in self._transports:
            try:
                transport.disconnect()
            except Exception as exc:
                log.warning("%s: closing a transport: %s", self.name, exc)
        self._sessions, self._transports = [], []

    def _disconnect(self) -> None:
        self._closing.set()
        self._wake.set()
        for thread in self._threads:
            thread.join(2.0)
        self._threads = []
        self._close_sessions()
        self._base = self._cyclic = None
        self._mirror = None

    # --- feedback (its own thread) ---------------------------------------------------------

    def _convert(self, t_asked: float, fb: Any) -> _Measured:
        b = fb.base
        q = np.radians([a.position for a in fb.actuators])
        q = (q + math.pi) % (2.0 * math.pi) - math.pi  # [0, 360) deg -> [-pi, pi) rad
        # A oneof member is read by its own name (the oneof is ``oneof_tool_feedback``).
        motors = fb.interconnect.gripper_feedback.motor
        return _Measured(
            t_asked=t_asked,
            p=np.array([b.tool_pose_x, b.tool_pose_y, b.tool_pose_z]),
            quat=tool_pose_to_tcp_quat(
                b.tool_pose_theta_x, b.tool_pose_theta_y, b.tool_pose_theta_z
            ),
            q=q,
            dq=np.radians([a.velocity for a in fb.actuators]),
            # tool_twist_linear_*: read as base frame, m/s (uncertain, see the module doc).
            v=np.array([b.tool_twist_linear_x, b.tool_twist_linear_y, b.tool_twist_linear_z]),
            gripper_percent=float(motors[0].position) if len(motors) else math.nan,
            active_state=int(b.active_state),
            fault_bank_a=int(b.fault_bank_a),
            fault_bank_b=int(b.fault_bank_b),
        )

    def _feedback_loop(self) -> None:
        period = 1.0 / self.config.feedback_rate_hz
        next_t = time.monotonic()
        while not self._closing.is_set():
            t_asked = time.monotonic()
            try:
                m = self._convert(t_asked, self._cyclic.RefreshFeedback())
            except Exception as exc:
                self._raise_fault(
                    f"no feedback from the arm ({type(exc).__name__}: {exc}); the arm is "
                    "stopped. Check the cable and the arm, then restart the service"
                )
                self._closing.wait(0.1)
                continue
            self._measured = m
            self.feedback_frames += 1
            if t_asked > self._cleared_at and (
                m.active_state != self._ready_state or m.fault_bank_a or m.fault_bank_b
            ):
                state = self._arm_states.get(m.active_state, str(m.active_state))
                self._raise_fault(
                    f"the arm reports {state} (fault bank a 0x{m.fault_bank_a:08x}, "
                    f"b 0x{m.fault_bank_b:08x}); it is stopped. Remove the cause (an e-stop, "
                    "a collision, a joint limit), then press 'Clear robot faults'"
                )
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._closing.wait(delay)
            else:
                next_t = time.monotonic()

    # --- the driver thread: every blocking command ------------------------------------------

    def _drive_loop(self) -> None:
        cfg = self.config
        base = self._base
        b_pb2 = self._api.Base_pb2 if self._api is not None else None
        assert b_pb2 is not None
        period = 1.0 / cfg.control_rate_hz
        moving = False
        last_twist: tuple[Vec3, Vec3] | None = None
        last_gripper: float | None = None
        last_gripper_t = -math.inf
        while not self._closing.is_set():
            self._wake.wait(period)
            self._wake.clear()
            if self._connection_lost:
                moving, last_twist = False, None
                continue
            try:
                if self._estop_requested:
                    self._estop_requested = False
                    base.ApplyEmergencyStop()
                    log.warning("%s: emergency stop applied", self.name)
                    moving, last_twist = False, None
                    continue
                if self._clear_requested:
                    self._clear_requested = False
                    base.ClearFaults()
                    servo = b_pb2.ServoingModeInformation()
                    servo.servoing_mode = b_pb2.SINGLE_LEVEL_SERVOING
                    base.SetServoingMode(servo)
                    self._cleared_at = time.monotonic()
                    with self._fault_lock:
                        self._fault = None
                    moving, last_twist = False, None
                    continue
                cmd = self._slot
                now = time.monotonic()
                expired = cmd is not None and now - cmd.t > cfg.command_timeout_s
                if (
                    self._fault is not None
                    or cmd is None
                    or expired
                    or (cmd.linear == _ZERO and cmd.angular_deg_s == _ZERO)
                ):
                    if moving:
                        base.Stop()
                        self.stops_sent += 1
                        if expired and self._fault is None:
                            self.watchdog_stops += 1
                            log.warning(
                                "%s: no command for %.0f ms: stopped the arm",
                                self.name,
                                (now - cmd.t) * 1e3 if cmd else math.inf,
                            )
                    moving, last_twist = False, None
                else:
                    key = (cmd.linear, cmd.angular_deg_s)
                    if key != last_twist:
                        command = b_pb2.TwistCommand()
                        command.reference_frame = b_pb2.CARTESIAN_REFERENCE_FRAME_BASE
                        command.duration = 0  # run until the next twist or Stop
                        tw = command.twist
                        tw.linear_x, tw.linear_y, tw.linear_z = cmd.linear
                        tw.angular_x, tw.angular_y, tw.angular_z = cmd.angular_deg_s
                        base.SendTwistCommand(command)
                        self.twists_sent += 1
                        moving, last_twist = True, key
                target = self._gripper_target
                if (
                    self._fault is None
                    and now - last_gripper_t >= 1.0 / cfg.gripper_rate_hz
                    and (
                        last_gripper is None
                        or abs(target - last_gripper) > cfg.gripper_deadband
                        or (target in (0.0, 1.0) and target != last_gripper)
                    )
                ):
                    grip = b_pb2.GripperCommand()
                    grip.mode = b_pb2.GRIPPER_POSITION
                    finger = grip.gripper.finger.add()
                    finger.finger_identifier = 1
                    finger.value = target
                    base.SendGripperCommand(grip)
                    self.gripper_commands_sent += 1
                    # From when the call returned: a thread held off before it cannot burst.
                    last_gripper, last_gripper_t = target, time.monotonic()
            except Exception as exc:
                self._raise_fault(
                    f"the arm refused a command ({type(exc).__name__}: {exc}); it is stopped. "
                    "Check the arm, then press 'Clear robot faults'"
                )
                moving, last_twist = False, None
                try:
                    base.Stop()
                except Exception as stop_exc:
                    log.error("%s: Stop() failed too: %s", self.name, stop_exc)
        if not self._connection_lost:
            try:
                base.Stop()
            except Exception as exc:
                log.warning("%s: final Stop() failed: %s", self.name, exc)

    # --- the Robot interface (the loop's thread) --------------------------------------------

    def _post(self, linear: Vec3, angular_deg_s: Vec3 = _ZERO) -> None:
        self._slot = _Command(time.monotonic(), linear, angular_deg_s)
        self._wake.set()

    def _reset(self, task: str, goal: str) -> None:
        self._post(_ZERO)
        asked = time.monotonic()
        if self._scene_setup is not None:
            self._scene_setup(task, goal)
        else:
            log.info(
                "%s: scene %s/%s: the arm stays where it is (place it and the object)",
                self.name,
                task,
                goal,
            )
        if self._mirror is not None:
            self._mirror.reset(task, goal)
        self._grasp_phase, self._grasp_succeeded = GraspPhase.IDLE, None
        self.set_gripper(0.0)
        # Hold the orientation of the first feedback after the scene is set (<= 0.1 s).
        deadline = asked + 0.1
        while (
            (m := self._measured) is not None and m.t_asked <= asked and time.monotonic() < deadline
        ):
            time.sleep(0.002)
        m = self._measured
        self._quat_hold = None if m is None else m.quat.copy()

    def _read_state(self) -> RobotState:
        m = self._measured
        assert m is not None  # connect() took a first frame
        opening = self.config.gripper_stroke_m * (1.0 - m.gripper_percent / 100.0)
        return RobotState(
            m.t_asked - self._t0,
            m.p,
            m.quat,
            m.q,
            m.dq,
            m.v,
            opening,
            self._grasp_phase,
            self._grasp_succeeded,
        )

    def _read_scene(self) -> ScenePoses:
        # The kinematic mirror: the twin's model at the arm's measured joints (forward
        # kinematics only, no physics). The object stays where the scene placed it: the
        # driver does not see it.
        m = self._measured
        mirror = self._mirror
        assert m is not None and mirror is not None  # connect() made both
        mirror.show_joints(m.q)
        return mirror.read_scene()

    def _command_velocity(self, v_ee_base: FloatArray, dt: float) -> FloatArray:
        cfg = self.config
        m = self._measured
        now = time.monotonic()
        age = math.inf if m is None else now - m.t_asked
        if age > cfg.feedback_lost_s:
            self._raise_fault(
                f"no feedback from the arm for {1e3 * age:.0f} ms; it is stopped. "
                "Check the cable and the arm, then restart the service"
            )
        if self._fault is not None or m is None or age > cfg.feedback_timeout_s:
            # Stale feedback: no motion on it (a hiccup of the host is not yet a fault).
            if age > cfg.feedback_timeout_s:
                self.stale_feedback_ticks += 1
            self._post(_ZERO)
            return np.zeros(3)
        p: Vec3 = (float(m.p[0]), float(m.p[1]), float(m.p[2]))
        if self._grasp_phase.running:
            v = self._grasp_step(m, now)
            v, _ = clamp_speed3(v, cfg.approach_speed_m_s)
        else:
            x, y, z = (float(c) for c in np.asarray(v_ee_base, dtype=float).reshape(3))
            v, _ = clamp_speed3((x, y, z), cfg.v_max_m_s)  # non-finite -> zero
            v, _ = brake_to_workspace3(v, p, cfg.workspace, cfg.workspace_brake_s)
        angular = self._orientation_hold(m) if v != _ZERO else _ZERO
        self._post(v, angular)
        return np.array(v)

    def _orientation_hold(self, m: _Measured) -> Vec3:
        """A small angular velocity (deg/s, base frame) toward the trial's start orientation."""
        cfg = self.config
        if self._quat_hold is None:
            return _ZERO
        err_deg = np.degrees(rotation_vector(self._quat_hold, m.quat))
        angle = float(np.linalg.norm(err_deg))
        if not math.isfinite(angle) or angle < cfg.orientation_deadband_deg:
            return _ZERO
        w = err_deg * cfg.orientation_gain_per_s
        speed = angle * cfg.orientation_gain_per_s
        if speed > cfg.w_max_deg_s:
            w = w * (cfg.w_max_deg_s / speed)
        return (float(w[0]), float(w[1]), float(w[2]))

    def _start_grasp(self) -> bool:
        m = self._measured
        if self._grasp_phase is not GraspPhase.IDLE or m is None or self._fault is not None:
            return False
        r = np.empty(9)
        import mujoco  # noqa: PLC0415

        mujoco.mju_quat2Mat(r, m.quat)
        approach_axis = r.reshape(3, 3)[:, 0]  # SoA Lab's TCP x
        self._grasp_target = m.p + tasks.APPROACH_DISTANCE_M * approach_axis
        self._enter(GraspPhase.APPROACH)
        return True

    def _enter(self, phase: GraspPhase) -> None:
        log.info("%s: grasp %s -> %s", self.name, self._grasp_phase.value, phase.value)
        self._grasp_phase = phase
        self._phase_t = time.monotonic()
        self._hold_t = None

    def _servo(self, m: _Measured, speed: float) -> tuple[Vec3, float]:
        err = self._grasp_target - m.p
        dist = float(np.linalg.norm(err))
        v = err * self.config.grasp_gain_per_s
        if dist * self.config.grasp_gain_per_s > speed:
            v = v * (speed / (dist * self.config.grasp_gain_per_s))
        return (float(v[0]), float(v[1]), float(v[2])), dist

    def _grasp_step(self, m: _Measured, now: float) -> Vec3:
        """The grasp action as the twin runs it: forward, close, lift; its command (m/s)."""
        cfg = self.config
        elapsed = now - self._phase_t
        phase = self._grasp_phase
        if phase is GraspPhase.APPROACH:
            v, dist = self._servo(m, cfg.approach_speed_m_s)
            if dist < cfg.grasp_arrive_m or elapsed >= cfg.grasp_move_timeout_s:
                self.set_gripper(1.0)
                self._gripper_trace.clear()
                self._enter(GraspPhase.CLOSE)
                return _ZERO
            return v
        if phase is GraspPhase.CLOSE:
            trace = self._gripper_trace
            trace.append((now, m.gripper_percent))
            window = [g for t, g in trace if now - t <= 0.3]
            still = (
                now - trace[0][0] >= 0.3 and len(window) >= 2 and max(window) - min(window) < 1.0
            )
            if (elapsed >= cfg.close_min_s and still) or elapsed >= cfg.close_timeout_s:
                # Stopped before fully closed: an object is between the fingers.
                self._object_held = m.gripper_percent < cfg.closed_empty_percent
                self._held_percent = m.gripper_percent
                self._grasp_target = m.p + np.array([0.0, 0.0, tasks.LIFT_HEIGHT_M])
                self._enter(GraspPhase.LIFT)
            return _ZERO
        if phase is GraspPhase.LIFT:
            v, dist = self._servo(m, cfg.approach_speed_m_s)
            if self._hold_t is None and (
                dist < cfg.grasp_arrive_m or elapsed >= cfg.grasp_move_timeout_s
            ):
                self._hold_t = now
            if self._hold_t is not None and now - self._hold_t >= cfg.hold_s:
                # Still stopped where it closed on the object: it came up between the
                # fingers. Closed further: it slipped out on the way up.
                self._object_held = (
                    self._object_held
                    and m.gripper_percent < cfg.closed_empty_percent
                    and m.gripper_percent - self._held_percent < cfg.slip_percent
                )
                self._grasp_succeeded = self._object_held
                log.info(
                    "%s: grasp %s (gripper stopped at %.0f %%)",
                    self.name,
                    "succeeded" if self._object_held else "failed",
                    m.gripper_percent,
                )
                self._enter(GraspPhase.SUCCEEDED if self._object_held else GraspPhase.FAILED)
                return _ZERO
            return v if self._hold_t is None else _ZERO
        return _ZERO

    def _stop(self) -> None:
        if self._grasp_phase.running:
            log.warning("%s: grasp aborted in phase %s", self.name, self._grasp_phase.value)
            self._grasp_succeeded = False
            self._enter(GraspPhase.FAILED)
        self._post(_ZERO)

    def _emergency_stop(self) -> None:
        self._stop()
        self._raise_fault(
            "emergency stop (E-STOP in the panel); the arm is stopped. Release the e-stop, "
            "then press 'Clear robot faults'"
        )
        self._estop_requested = True
        self._wake.set()

    def _clear_faults(self) -> None:
        if self._connection_lost:
            raise RobotError(
                f"{self.name}: the connection to the arm is lost; faults cannot be cleared. "
                "Check the cable and the arm, then restart the service"
            )
        self._clear_requested = True
        self._wake.set()
