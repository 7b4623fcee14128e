"""Joystick axes to the user's command a_user, as in the paper.

Paper, "System implementation" / "User input": forward and backward movement
of the joystick moves the end effector in x (away from / toward the
participant), left and right in y, and twisting the stick about its own axis
in z (up and down). Each axis passes a deadzone, is rescaled so that motion
starts smoothly at the deadzone's edge, and full deflection means ``v_max``.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from backend.inputs.state import InputState

FloatArray = npt.NDArray[np.float64]

DEFAULT_DEADZONE = 0.1


def apply_deadzone(axis: float, deadzone: float = DEFAULT_DEADZONE) -> float:
    """Map an axis in [-1, 1] through a deadzone: 0 inside it, rescaled to [-1, 1] outside.

    A value that is not a finite number (NaN, +-inf) maps to 0: no motion, never
    full deflection.
    """
    magnitude = abs(axis)
    # Written so that NaN (every comparison False) and inf fall into the zero branch.
    if not deadzone < magnitude < math.inf:
        return 0.0
    return math.copysign(min(1.0, (magnitude - deadzone) / (1.0 - deadzone)), axis)


def joystick_to_velocity(
    state: InputState, *, v_max: float = 0.1, deadzone: float = DEFAULT_DEADZONE
) -> FloatArray:
    """The user's command a_user (m/s, base frame, shape (3,)) for joystick ``state``.

    Stick forward (+y) gives +x, stick right (+x) gives -y (the base frame's y
    points left), twist (+twist) gives +z. The norm is capped at ``v_max``, so a
    diagonal deflection is no faster than a straight one.
    """
    return np.array(joystick_to_velocity3(state, v_max, deadzone))


def joystick_to_velocity3(
    state: InputState, v_max: float, deadzone: float
) -> tuple[float, float, float]:
    """``joystick_to_velocity`` as plain floats (for the control tick)."""
    vx = v_max * apply_deadzone(state.y, deadzone)
    vy = -v_max * apply_deadzone(state.x, deadzone)
    vz = v_max * apply_deadzone(state.twist, deadzone)
    speed = math.sqrt(vx * vx + vy * vy + vz * vz)
    if speed > v_max:
        scale = v_max / speed
        vx, vy, vz = vx * scale, vy * scale, vz * scale
    return vx, vy, vz


def velocity_to_joystick(
    v_ee_base: npt.ArrayLike, *, v_max: float = 0.1, deadzone: float = DEFAULT_DEADZONE
) -> tuple[float, float, float]:
    """Axes (x, y, twist) that make ``joystick_to_velocity`` return ``v_ee_base``.

    The inverse of the mapping for commands within ``v_max`` per axis; axes are
    clipped to [-1, 1]. Used by the scripted participant, which thinks in
    velocities and moves a stick.
    """
    vx, vy, vz = np.asarray(v_ee_base, dtype=float).reshape(3).tolist()

    def undo(fraction: float) -> float:
        if fraction == 0.0:
            return 0.0
        raw = deadzone + min(1.0, abs(fraction)) * (1.0 - deadzone)
        return math.copysign(min(1.0, raw), fraction)

    return undo(-vy / v_max), undo(vx / v_max), undo(vz / v_max)
