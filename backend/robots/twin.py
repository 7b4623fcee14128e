"""The MuJoCo twin as a ``Robot``: the default driver, needing no hardware.

Physics advances only inside ``command_velocity``, by exactly the ``dt`` the
loop asks for, so the same driver serves the real-time loop and the
as-fast-as-possible one, and a run is reproducible step for step.
"""

from __future__ import annotations

import numpy as np

from backend.robots.base import FloatArray, Robot, RobotState, ScenePoses
from sim.twin import Twin


class TwinRobot(Robot):
    """The MuJoCo twin of the Gen3 with its 2F-85 (see ``sim.twin.Twin``)."""

    name = "twin"

    def __init__(self, *, control_rate_hz: float = 500.0, timestep_s: float = 0.002) -> None:
        super().__init__()
        steps = control_rate_hz * timestep_s
        if not (control_rate_hz > 0 and abs(1.0 / steps - round(1.0 / steps)) < 1e-9):
            raise ValueError(
                f"control_rate_hz={control_rate_hz} must divide the physics rate "
                f"{1.0 / timestep_s:g} Hz (500, 250, 100, ... with a 2 ms timestep)"
            )
        self.control_rate_hz = control_rate_hz
        self.timestep_s = timestep_s
        self._twin: Twin | None = None

    @property
    def twin(self) -> Twin:
        """The simulation behind the driver (for tests and tools; the view reads ``read_scene``)."""
        if self._twin is None:
            raise RuntimeError("twin: not connected; call connect() first")
        return self._twin

    def _connect(self) -> None:
        self._twin = Twin(timestep=self.timestep_s)

    def _disconnect(self) -> None:
        self._twin = None

    def _reset(self, task: str, goal: str) -> None:
        self.twin.reset(task, goal)

    # The two calls of every control tick, without the base class's extra layer (and the
    # ``twin`` property): the same connection check, then straight to the simulation.
    def read_state(self) -> RobotState:
        """The robot's current state (see ``Robot.read_state``)."""
        twin = self._twin
        if twin is None or not self._connected:
            self._require_connection("read_state")
            twin = self.twin
        return RobotState(*twin.read_tick())

    def command_velocity(self, v_ee_base: FloatArray, dt: float) -> FloatArray:
        """Step the twin with ``v_ee_base`` for ``dt`` (see ``Robot.command_velocity``)."""
        twin = self._twin
        if twin is None or not self._connected:
            self._require_connection("command_velocity")
            twin = self.twin
        return twin.step(v_ee_base, dt)

    def _read_state(self) -> RobotState:
        return RobotState(*self.twin.read_tick())

    def _read_scene(self) -> ScenePoses:
        return self.twin.read_scene()

    def _command_velocity(self, v_ee_base: FloatArray, dt: float) -> FloatArray:
        return self.twin.step(v_ee_base, dt)

    def _start_grasp(self) -> bool:
        return self.twin.start_grasp()

    def _stop(self) -> None:
        # The twin moves only inside step(). Stopping aborts a running grasp action and
        # steps with zero velocity; the twin's acceleration limit brings the joints to rest
        # over a few tens of milliseconds of further zero steps (the loop keeps ticking).
        if self._twin is not None:
            self._twin.abort_grasp()
            self._twin.step(np.zeros(3), self.timestep_s)
