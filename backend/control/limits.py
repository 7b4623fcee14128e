"""Safety limits on the commanded TCP velocity, as pure clamp functions.

Each function takes a candidate command ``v_ee_base`` (m/s, base frame, shape
(3,)) and returns the command that may be sent, with a flag saying whether the
limit changed it; the control loop records every flag in the tick's sample.
Limits only ever reduce motion: none of them can make the arm go faster or
leave the workspace.

The workspace box is enforced on where the arm *is*: ``brake_to_workspace``
limits the velocity toward each face by the measured distance to it,
``v_toward <= max(0, d) / tau``. The rule is shared by every driver (the loop
applies it to the twin at 500 Hz; a Gen3 driver applies it with its own
``tau``). Why ``d / tau`` rather than a constant deceleration ``sqrt(2 a d)``:
the arm follows a command with a lag (the twin's servo is first order with
time constant ``tau_arm`` = 8 ms, plus a control period), and with ``d / tau``
the approach is a linear system, ``tau_arm d'' + d' + d / tau = 0``, which is
overdamped for ``tau >= 4 tau_arm`` and so never crosses ``d = 0``, whatever the
speed it arrives at. ``sqrt(2 a d)`` has an infinite gain at the face and would
overshoot by the lag times the speed there. The cost: the last millimetres are
covered exponentially (from 0.1 m/s, within 0.5 mm of the face after about
``tau`` * 5 = 0.25 s at ``tau`` = 0.05 s). A TCP found outside the box (pushed
there by contact) has ``d < 0``: no velocity toward that face at all, motion
back in is free.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Workspace:
    """An axis-aligned box the TCP must stay in (m, base frame)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def __post_init__(self) -> None:
        if len(self.lo) != 3 or len(self.hi) != 3:
            raise ValueError(f"workspace bounds must be 3-vectors, got lo={self.lo}, hi={self.hi}")
        for axis, (a, b) in enumerate(zip(self.lo, self.hi, strict=True)):
            if not (math.isfinite(a) and math.isfinite(b) and a < b):
                raise ValueError(
                    f"workspace axis {'xyz'[axis]}: need finite lo < hi, got lo={a}, hi={b}"
                )

    def contains(self, p: npt.ArrayLike, *, tol: float = 0.0) -> bool:
        """Whether ``p`` (m, base frame) lies inside the box, widened by ``tol`` (m)."""
        point = np.asarray(p, dtype=float).reshape(3).tolist()
        return all(
            lo - tol <= c <= hi + tol for c, lo, hi in zip(point, self.lo, self.hi, strict=True)
        )


def clamp_speed3(v: Vec3, v_max: float) -> tuple[Vec3, bool]:
    """``clamp_speed`` on plain floats."""
    x, y, z = v
    speed = math.sqrt(x * x + y * y + z * z)
    if not math.isfinite(speed):
        return (0.0, 0.0, 0.0), True
    if speed <= v_max:
        return v, False
    scale = v_max / speed
    return (x * scale, y * scale, z * scale), True


def clamp_to_workspace3(v: Vec3, p: Vec3, workspace: Workspace, dt: float) -> tuple[Vec3, bool]:
    """``clamp_to_workspace`` on plain floats."""
    out = list(v)
    limited = False
    lo, hi = workspace.lo, workspace.hi
    for i in range(3):
        vi = out[i]
        if vi > 0.0:
            room = hi[i] - p[i]
            if vi * dt > room:
                out[i] = max(0.0, room / dt)
                limited = True
        elif vi < 0.0:
            room = p[i] - lo[i]
            if -vi * dt > room:
                out[i] = -max(0.0, room / dt)
                limited = True
    if not limited:
        return v, False
    return (out[0], out[1], out[2]), True


#: Braking time constant of the workspace rule for the twin (s): at least 4 x the servo's
#: 8 ms time constant plus a 2 ms control period, so the approach to a face is overdamped.
WORKSPACE_BRAKE_S = 0.05


def brake_to_workspace3(
    v: Vec3, p: Vec3, workspace: Workspace, tau_s: float = WORKSPACE_BRAKE_S
) -> tuple[Vec3, bool]:
    """``brake_to_workspace`` on plain floats."""
    x, y, z = v
    px, py, pz = p
    (lx, ly, lz), (hx, hy, hz) = workspace.lo, workspace.hi
    inv = 1.0 / tau_s
    limited = False
    if x > 0.0:
        cap = max(0.0, hx - px) * inv
        if x > cap:
            x, limited = cap, True
    elif x < 0.0:
        cap = max(0.0, px - lx) * inv
        if -x > cap:
            x, limited = -cap, True
    if y > 0.0:
        cap = max(0.0, hy - py) * inv
        if y > cap:
            y, limited = cap, True
    elif y < 0.0:
        cap = max(0.0, py - ly) * inv
        if -y > cap:
            y, limited = -cap, True
    if z > 0.0:
        cap = max(0.0, hz - pz) * inv
        if z > cap:
            z, limited = cap, True
    elif z < 0.0:
        cap = max(0.0, pz - lz) * inv
        if -z > cap:
            z, limited = -cap, True
    if not limited:
        return v, False
    return (x, y, z), True


def brake_to_workspace(
    v_ee_base: npt.ArrayLike,
    p_ee_base: npt.ArrayLike,
    workspace: Workspace,
    tau_s: float = WORKSPACE_BRAKE_S,
) -> tuple[FloatArray, bool]:
    """Limit the velocity toward each face of ``workspace`` by the distance to it.

    ``v_ee_base`` (m/s, base frame) is the candidate command, ``p_ee_base`` (m, base
    frame) the *measured* TCP position, ``tau_s`` (s, > 0) the braking time constant.
    Per axis, the component toward a face is at most ``max(0, d) / tau_s`` with ``d``
    the distance to that face (negative outside the box): the TCP slows down as it
    nears a face and stops on it, and a TCP outside may only move back in. Motion
    away from a face is never changed. Returns the command and whether it changed.
    """
    if not tau_s > 0.0:
        raise ValueError(f"tau_s must be positive, got {tau_s!r}")
    v = np.asarray(v_ee_base, dtype=float).reshape(3).tolist()
    p = np.asarray(p_ee_base, dtype=float).reshape(3).tolist()
    out, limited = brake_to_workspace3((v[0], v[1], v[2]), (p[0], p[1], p[2]), workspace, tau_s)
    return np.array(out), limited


#: Why a grasp was refused, as the panel shows it.
GRASP_EDGE_MESSAGE = "too close to the workspace edge"


def grasp_path_inside3(
    p: Vec3, approach_axis: Vec3, workspace: Workspace, approach_m: float, lift_m: float
) -> bool:
    """Whether the grasp action's path from ``p`` stays in ``workspace``.

    The grasp moves the TCP ``approach_m`` along ``approach_axis`` (a unit vector,
    base frame), closes, then lifts ``lift_m`` along +z: two straight segments. The box
    is convex, so the path stays inside when both ends do (``p`` itself is where the
    TCP is; the braking rule keeps it inside). Distances in m, base frame.
    """
    px, py, pz = p
    ax, ay, az = approach_axis
    end = (px + approach_m * ax, py + approach_m * ay, pz + approach_m * az)
    top = (end[0], end[1], end[2] + lift_m)
    lo, hi = workspace.lo, workspace.hi
    return all(lo[i] <= end[i] <= hi[i] and lo[i] <= top[i] <= hi[i] for i in range(3))


def clamp_speed(v_ee_base: npt.ArrayLike, v_max: float) -> tuple[FloatArray, bool]:
    """Scale ``v_ee_base`` (m/s) down so that its norm is at most ``v_max`` (m/s).

    The direction is kept. Non-finite input becomes zero (and counts as limited):
    the arm never moves on invalid numbers.
    """
    v = np.asarray(v_ee_base, dtype=float).reshape(3).tolist()
    out, limited = clamp_speed3((v[0], v[1], v[2]), v_max)
    return np.array(out), limited


def clamp_to_workspace(
    v_ee_base: npt.ArrayLike, p_ee_base: npt.ArrayLike, workspace: Workspace, dt: float
) -> tuple[FloatArray, bool]:
    """Remove the part of ``v_ee_base`` that would take the TCP out of ``workspace``.

    A one-period prediction on the command alone: it does not account for the arm's
    lag, so the arm can end up beyond a face (the loop uses ``brake_to_workspace``).
    Per axis: if moving for ``dt`` seconds from ``p_ee_base`` would cross a face
    of the box, that component is reduced so the TCP stops on the face (or set
    to zero when the TCP is already on or past it). Motion back into the box is
    always allowed, so the arm can never be trapped outside it.
    """
    v = np.asarray(v_ee_base, dtype=float).reshape(3).tolist()
    p = np.asarray(p_ee_base, dtype=float).reshape(3).tolist()
    out, limited = clamp_to_workspace3((v[0], v[1], v[2]), (p[0], p[1], p[2]), workspace, dt)
    return np.array(out), limited


def is_stale(input_age_s: float, max_age_s: float) -> bool:
    """Whether an input that is ``input_age_s`` seconds old must not move the arm.

    A negative or non-finite age (a clock that went backwards, or no input at
    all, passed as ``inf``) is stale too.
    """
    return not (0.0 <= input_age_s <= max_age_s)
