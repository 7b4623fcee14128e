"""The interface every robot driver honours: the MuJoCo twin, and the Kinova Gen3.

A driver is stateful hardware (or its stand-in) behind a connection: every
call but ``connect`` requires one, and says so when it is missing. Commands
are TCP velocities in the base frame; ``command_velocity`` returns what was
actually sent after the driver's own limits, so the loop records the truth.
A driver declares the control rate it wants (the twin steps physics at 500 Hz;
the Gen3's Kortex twist commands run at about 40 Hz), and the loop runs at it.
``read_scene`` is what the 3D view draws: the twin's own bodies, or for an arm
without a simulation a kinematic mirror of it (a model at its measured joints).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from sim.grasp_phase import GraspPhase  # part of the interface: drivers report these
from sim.scene_poses import ScenePoses  # part of the interface: what the view draws

FloatArray = npt.NDArray[np.float64]


class RobotError(RuntimeError):
    """A robot driver failed; the message says what to do next."""


class RobotNotConnectedError(RobotError):
    """A call that needs a connection came before ``connect()`` or after ``disconnect()``."""


@dataclass(slots=True)
class RobotState:  # not frozen: a frozen init costs 4x, at 500 Hz
    """One reading of the robot.

    ``t`` is the robot's own clock (s; simulated time on the twin). Positions are
    in the base frame: ``p_tcp`` (m, shape (3,)), ``quat_tcp`` (w, x, y, z, shape
    (4,)); ``q`` (rad, shape (7,)) and ``dq`` (rad/s, shape (7,)) are the arm's
    joints; ``v_tcp_base`` is the TCP's linear velocity as the robot measures it
    (m/s, base frame, shape (3,)); ``gripper_opening`` is the distance between the
    finger pads (m). ``grasp_succeeded`` is the driver's verdict when the grasp
    action ends (the twin: held and rose); ``grasp_first_close`` the paper's, whether
    the object was inside the gripper after its first closing (None until the gripper
    closed, or when the driver cannot tell).
    """

    t: float
    p_tcp: FloatArray
    quat_tcp: FloatArray
    q: FloatArray
    dq: FloatArray
    v_tcp_base: FloatArray
    gripper_opening: float
    grasp_phase: GraspPhase
    grasp_succeeded: bool | None
    grasp_first_close: bool | None = None
    #: The task object's centre (m, (3,)) and orientation (w, x, y, z, (4,)): the twin
    #: knows them, a real arm does not (None).
    p_object: FloatArray | None = None
    quat_object: FloatArray | None = None


class Robot(ABC):
    """A robot the control loop can drive."""

    #: Short name, as shown in health checks and recorded with each trial.
    name: str
    #: The rate (Hz) at which this driver wants velocity commands.
    control_rate_hz: float

    def __init__(self) -> None:
        self._connected = False

    @property
    def connected(self) -> bool:
        """Whether ``connect()`` has succeeded and ``disconnect()`` has not been called."""
        return self._connected

    def connect(self) -> None:
        """Open the connection (idempotent)."""
        if not self._connected:
            self._connect()
            self._connected = True

    def disconnect(self) -> None:
        """Stop the arm and close the connection (idempotent)."""
        if self._connected:
            try:
                self._stop()
            finally:
                self._disconnect()
                self._connected = False

    def reset(self, task: str, goal: str) -> None:
        """Set up ``task`` with the object at ``goal``'s placement and the arm at the start pose."""
        self._require_connection("reset")
        self._reset(task, goal)

    def read_state(self) -> RobotState:
        """The robot's current state."""
        self._require_connection("read_state")
        return self._read_state()

    def read_scene(self) -> ScenePoses:
        """The scene's bodies now (the arm, the gripper, the object), for the 3D view.

        Call it from the control thread (the view publishes from a tick listener):
        a driver may update a mirror model here. Cheap: a few microseconds.
        """
        self._require_connection("read_scene")
        return self._read_scene()

    def command_velocity(self, v_ee_base: FloatArray, dt: float) -> FloatArray:
        """Command TCP velocity ``v_ee_base`` (m/s, base frame) for the next ``dt`` seconds.

        Returns the velocity actually sent after the driver's limits (shape (3,));
        while a grasp action runs, the grasp's own command (it moves the arm).
        """
        self._require_connection("command_velocity")
        return self._command_velocity(v_ee_base, dt)

    def start_grasp(self) -> bool:
        """Start the grasp action; False when one is running or has already finished."""
        self._require_connection("start_grasp")
        return self._start_grasp()

    def stop(self) -> None:
        """Bring the arm to rest now (zero velocity)."""
        self._require_connection("stop")
        self._stop()

    @property
    def fault(self) -> str | None:
        """Why the robot may not move now (what happened and what to do), or None.

        A driver that can fault (the Gen3) stops the arm and keeps the reason until
        ``clear_faults()``; the control service interrupts a running trial with it.
        Cheap: the loop reads it every tick. The twin never faults.
        """
        return None

    def clear_faults(self) -> None:
        """Clear the robot's faults: only ever on an explicit request by the experimenter."""
        self._require_connection("clear_faults")
        self._clear_faults()

    def emergency_stop(self) -> None:
        """The emergency stop: stop now and (on an arm that has one) latch its e-stop.

        Leaving it needs ``clear_faults()`` on such an arm. Never blocks.
        """
        self._require_connection("emergency_stop")
        self._emergency_stop()

    def _clear_faults(self) -> None:  # noqa: B027 (a default, not abstract: the twin has none)
        """Clear faults (default: there are none)."""

    def _emergency_stop(self) -> None:
        """Latch the emergency stop (default: ``_stop()``)."""
        self._stop()

    def _require_connection(self, call: str) -> None:
        if not self._connected:
            raise RobotNotConnectedError(
                f"{self.name}: {call}() needs a connection; call connect() first"
            )

    @abstractmethod
    def _connect(self) -> None: ...

    @abstractmethod
    def _disconnect(self) -> None: ...

    @abstractmethod
    def _reset(self, task: str, goal: str) -> None: ...

    @abstractmethod
    def _read_state(self) -> RobotState: ...

    @abstractmethod
    def _read_scene(self) -> ScenePoses: ...

    @abstractmethod
    def _command_velocity(self, v_ee_base: FloatArray, dt: float) -> FloatArray: ...

    @abstractmethod
    def _start_grasp(self) -> bool: ...

    @abstractmethod
    def _stop(self) -> None: ...
