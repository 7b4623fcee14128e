"""The paper's shared-autonomy equations as pure functions.

Every function here follows the paper's section "System implementation":

- *Autonomous command generation*: the robot's command points along the straight
  line from the end effector to the pre-grasp goal, at the arm's maximum speed
  (0.1 m/s) until it is very close to the goal, where it slows down and stops.
- *Command arbitration* (Eq. 1): ``a_out = alpha * a_robot + (1 - alpha) * a_user``,
  applied to the *direction* of the commands only; the magnitude is the user's.
- *Metrics* (Eq. 2): the disagreement angle
  ``theta_d = atan2(|a_out x a_user|, a_out . a_user)``.

Beyond the paper, ``agency_cap_alpha`` caps alpha so that the arbitrated
command never departs more than ``theta_max`` from the user's (the
``agency_cap`` assistance).

All vectors are Cartesian TCP velocities or positions in the robot's base frame
(x forward, away from the participant; y left; z up), shape (3,), in m/s or m.

The functions are written on plain floats internally: they run at every control
tick (500 Hz on the twin), where numpy's per-call overhead on 3-vectors would
dominate their cost.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
#: A 3-vector as plain floats: what the control tick computes with.
Vec3 = tuple[float, float, float]

#: Below this norm a blended direction counts as zero (the two units cancel).
DIRECTION_EPS = 1e-9
#: The zero command every function here returns (one object: a caller may test ``is``).
ZERO_VEC: Vec3 = (0.0, 0.0, 0.0)
_ZERO = ZERO_VEC


def as_vec3(name: str, v: npt.ArrayLike) -> Vec3:
    """Return ``v`` as three finite floats, or raise ``ValueError`` naming ``name``."""
    try:
        arr = v if type(v) is np.ndarray else np.asarray(v, dtype=float)
        if arr.shape != (3,):
            raise ValueError(f"shape {arr.shape}")
        x, y, z = (float(c) for c in arr.tolist())
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a 3-vector of numbers, got {v!r}") from exc
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise ValueError(f"{name} must be finite, got {v!r}")
    return x, y, z


def norm3(v: Vec3) -> float:
    """Euclidean norm of a 3-vector."""
    x, y, z = v
    return math.sqrt(x * x + y * y + z * z)


# --- the equations on plain floats (the control tick calls these directly) ------------


def robot_command3(
    p_ee: Vec3, p_goal: Vec3, v_max: float, slow_radius: float, goal_tol: float
) -> Vec3:
    """``robot_command`` on validated floats."""
    dx, dy, dz = p_goal[0] - p_ee[0], p_goal[1] - p_ee[1], p_goal[2] - p_ee[2]
    dist = math.sqrt(dx * dx + dy * dy + dz * dz)
    if dist <= goal_tol or dist == 0.0:
        return _ZERO
    scale = v_max * min(1.0, dist / slow_radius) / dist
    return dx * scale, dy * scale, dz * scale


def arbitrate3(a_user: Vec3, a_robot: Vec3, alpha: float) -> Vec3:
    """``arbitrate`` on validated floats."""
    ux, uy, uz = a_user
    rx, ry, rz = a_robot
    user_speed = math.sqrt(ux * ux + uy * uy + uz * uz)
    if user_speed == 0.0:
        return _ZERO
    w_user = (1.0 - alpha) / user_speed
    robot_speed = math.sqrt(rx * rx + ry * ry + rz * rz)
    w_robot = alpha / robot_speed if robot_speed > 0.0 else 0.0
    bx = w_robot * rx + w_user * ux
    by = w_robot * ry + w_user * uy
    bz = w_robot * rz + w_user * uz
    blend = math.sqrt(bx * bx + by * by + bz * bz)
    if blend < DIRECTION_EPS:
        return _ZERO
    scale = user_speed / blend
    return bx * scale, by * scale, bz * scale


def disagreement_angle3(a_out: Vec3, a_user: Vec3) -> float:
    """``disagreement_angle`` on validated floats."""
    ox, oy, oz = a_out
    ux, uy, uz = a_user
    if (ox == 0.0 and oy == 0.0 and oz == 0.0) or (ux == 0.0 and uy == 0.0 and uz == 0.0):
        return math.nan
    cx = oy * uz - oz * uy
    cy = oz * ux - ox * uz
    cz = ox * uy - oy * ux
    return math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), ox * ux + oy * uy + oz * uz)


def agency_cap_alpha3(
    a_user: Vec3, a_robot: Vec3, alpha_requested: float, theta_max_rad: float
) -> tuple[float, bool]:
    """``agency_cap_alpha`` on validated floats."""
    ux, uy, uz = a_user
    rx, ry, rz = a_robot
    if (ux == 0.0 and uy == 0.0 and uz == 0.0) or (rx == 0.0 and ry == 0.0 and rz == 0.0):
        return alpha_requested, False
    cx = uy * rz - uz * ry
    cy = uz * rx - ux * rz
    cz = ux * ry - uy * rx
    phi = math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), ux * rx + uy * ry + uz * rz)
    if phi <= theta_max_rad:
        return alpha_requested, False
    s = math.sin(theta_max_rad)
    alpha_cap = s / (math.sin(phi - theta_max_rad) + s)
    if alpha_requested <= alpha_cap:
        return alpha_requested, False
    return alpha_cap, True


def goal_rule3(
    a_out: Vec3, a_user: Vec3, a_robot: Vec3, p_ee: Vec3, p_goal: Vec3, goal_tol: float
) -> tuple[Vec3, bool]:
    """``apply_goal_rule`` on validated floats."""
    ox, oy, oz = a_out
    ux, uy, uz = a_user
    dx, dy, dz = p_goal[0] - p_ee[0], p_goal[1] - p_ee[1], p_goal[2] - p_ee[2]
    out_speed = math.sqrt(ox * ox + oy * oy + oz * oz)
    if math.sqrt(dx * dx + dy * dy + dz * dz) <= goal_tol:
        if ux * dx + uy * dy + uz * dz < 0.0:
            return a_user, a_user != a_out
        return _ZERO, out_speed > 0.0
    cap = norm3(a_robot)
    if out_speed > cap and ox * dx + oy * dy + oz * dz > 0.0:
        scale = cap / out_speed
        return (ox * scale, oy * scale, oz * scale), True
    return a_out, False


# --- the public API: validated, on arrays ----------------------------------------------


def robot_command(
    p_ee: npt.ArrayLike,
    p_goal: npt.ArrayLike,
    *,
    v_max: float = 0.1,
    slow_radius: float = 0.05,
    goal_tol: float = 0.005,
) -> FloatArray:
    """The robot's autonomous command a_robot (m/s, base frame, shape (3,)).

    Paper, "System implementation" / "Autonomous command generation": the
    direction is the straight line from the end effector ``p_ee`` to the goal
    ``p_goal`` (both m, base frame); the speed is ``v_max`` until the end effector
    is close to the goal, where it slows down until stopping at the goal pose:
    ``v_max * min(1, dist / slow_radius)`` while ``dist > goal_tol``, zero within
    ``goal_tol``.

    Raises ``ValueError`` for non-finite positions or non-positive parameters.
    """
    ee = as_vec3("p_ee", p_ee)
    goal = as_vec3("p_goal", p_goal)
    if not (v_max > 0 and slow_radius > 0 and goal_tol >= 0):
        raise ValueError(
            "need v_max > 0, slow_radius > 0 and goal_tol >= 0, got "
            f"v_max={v_max}, slow_radius={slow_radius}, goal_tol={goal_tol}"
        )
    return np.array(robot_command3(ee, goal, v_max, slow_radius, goal_tol))


def check_alpha(alpha: object) -> float:
    """``alpha`` as a float in [0, 1], or ``ValueError``."""
    if isinstance(alpha, bool) or not (
        isinstance(alpha, (int, float, np.floating)) and 0.0 <= alpha <= 1.0
    ):
        raise ValueError(f"alpha must be a number in [0, 1], got {alpha!r}")
    return float(alpha)


def arbitrate(a_user: npt.ArrayLike, a_robot: npt.ArrayLike, alpha: float) -> FloatArray:
    """Blend the user's and the robot's commands into a_out (m/s, shape (3,)).

    Paper, "System implementation" / "Command arbitration", Eq. 1 applied to
    directions: the system "arbitrates by sharing the velocity direction of the
    commands but not the magnitude", so

        direction = normalize(alpha * unit(a_robot) + (1 - alpha) * unit(a_user))
        |a_out|   = |a_user|

    where the unit of a zero vector is zero. ``alpha = 0`` is teleoperation,
    ``alpha = 1`` full autonomy. The result is zero when ``a_user`` is zero ("the
    robot does not move unless the user is using the joystick") or when the
    blended direction is numerically zero (opposite units at alpha = 0.5, or
    alpha = 1 with the robot at its goal).

    Raises ``ValueError`` when ``alpha`` is outside [0, 1] or any input is not finite.
    """
    a = check_alpha(alpha)
    return np.array(arbitrate3(as_vec3("a_user", a_user), as_vec3("a_robot", a_robot), a))


def disagreement_angle(a_out: npt.ArrayLike, a_user: npt.ArrayLike) -> float:
    """The disagreement angle theta_d in radians, in [0, pi].

    Paper, "Metrics", Eq. 2: ``theta_d = atan2(|a_out x a_user|, a_out . a_user)``
    between the executed command ``a_out`` and the user's command ``a_user``.
    NaN when either vector is zero (no direction to disagree with).
    """
    return disagreement_angle3(as_vec3("a_out", a_out), as_vec3("a_user", a_user))


def check_theta_max(theta_max_rad: object) -> float:
    """``theta_max_rad`` as a float in (0, pi], or ``ValueError``."""
    if isinstance(theta_max_rad, bool) or not (
        isinstance(theta_max_rad, (int, float, np.floating)) and 0.0 < theta_max_rad <= math.pi
    ):
        raise ValueError(f"theta_max must be an angle in (0, pi] rad, got {theta_max_rad!r}")
    return float(theta_max_rad)


def agency_cap_alpha(
    a_user: npt.ArrayLike, a_robot: npt.ArrayLike, alpha_requested: float, theta_max_rad: float
) -> tuple[float, bool]:
    """The largest alpha <= ``alpha_requested`` keeping Eq. 1 within ``theta_max_rad`` of a_user.

    Returns ``(alpha_used, bound)``; ``bound`` is True when the cap lowered alpha.

    Derivation. Eq. 1 blends the unit directions ``u = unit(a_user)`` and
    ``r = unit(a_robot)``: ``b(alpha) = alpha r + (1 - alpha) u``. Let ``phi`` in
    [0, pi] be the angle between ``u`` and ``r``. In their plane, ``b`` has the
    component ``(1 - alpha) + alpha cos(phi)`` along ``u`` and ``alpha sin(phi)``
    across it, so the disagreement angle theta(alpha) between ``b`` and ``u`` obeys

        tan(theta) = alpha sin(phi) / ((1 - alpha) + alpha cos(phi)),

    which rises monotonically from 0 at alpha = 0 to ``phi`` at alpha = 1 (for
    ``phi < pi``). Hence:

    - ``phi <= theta_max``: no alpha breaks the bound; alpha is not capped.
    - otherwise theta(alpha) = theta_max has the single root (cross-multiply
      ``alpha sin(phi) cos(theta_max) = sin(theta_max) ((1 - alpha) + alpha cos(phi))``)

          alpha_cap = sin(theta_max) / (sin(phi - theta_max) + sin(theta_max)),

      and ``alpha_used = min(alpha_requested, alpha_cap)``. The denominator is at
      least ``sin(theta_max) > 0`` because ``0 < phi - theta_max <= pi - theta_max``.

    Degenerate inputs: a zero ``a_user`` (Eq. 1 then gives no motion at all) or a
    zero ``a_robot`` (the blend is the user's direction: theta = 0) never bind.
    Opposite directions (``phi = pi``) give ``alpha_cap = 1/2`` for any theta_max
    below pi: below 1/2 the blend points along ``u`` (theta = 0), at exactly 1/2 it
    is zero and ``arbitrate`` commands no motion (theta_d undefined), so the arm
    never moves against the user.

    Continuity: ``alpha_cap`` is continuous in ``phi`` (it is 1 at
    ``phi = theta_max``, where the cap starts binding) with
    ``|d alpha_cap / d phi| <= 1 / sin(theta_max)``; so ``alpha_used`` is
    continuous in the requested alpha (slope at most 1) and in both directions
    away from zero vectors.

    The bound is on the arbitrated command; the goal rule and the speed limit
    only scale it (direction kept), while the workspace box may turn it (the
    safety limits come first, flagged by ``workspace_limited``).

    Raises ``ValueError`` when ``alpha_requested`` is outside [0, 1],
    ``theta_max_rad`` outside (0, pi], or any input is not finite.
    """
    a = check_alpha(alpha_requested)
    theta_max = check_theta_max(theta_max_rad)
    return agency_cap_alpha3(as_vec3("a_user", a_user), as_vec3("a_robot", a_robot), a, theta_max)


def apply_goal_rule(
    a_out: npt.ArrayLike,
    a_user: npt.ArrayLike,
    a_robot: npt.ArrayLike,
    p_ee: npt.ArrayLike,
    p_goal: npt.ArrayLike,
    *,
    goal_tol: float = 0.005,
) -> tuple[FloatArray, bool]:
    """The paper's goal rule on top of Eq. 1; returns (a_out, limited).

    Paper, "System implementation" / "Command arbitration": "The velocity
    magnitude is determined by the joystick, unless the end effector is very
    close to the goal pose", and "the robot does not move unless ... the end
    effector is not within some Euclidean threshold to the goal pose".

    - Approaching the goal, ``|a_out|`` is capped by ``|a_robot|`` (which itself
      falls off linearly inside the slow radius), so the arm slows and stops at
      the goal pose. The cap applies only while ``a_out`` moves the end effector
      toward the goal: leaving it is never slowed.
    - Within ``goal_tol`` the output is zero, except that a user command pointing
      away from the goal passes through unchanged as plain teleoperation, so a
      participant is never trapped at the goal.

    ``limited`` is True when the rule changed ``a_out``.
    """
    out, limited = goal_rule3(
        as_vec3("a_out", a_out),
        as_vec3("a_user", a_user),
        as_vec3("a_robot", a_robot),
        as_vec3("p_ee", p_ee),
        as_vec3("p_goal", p_goal),
        goal_tol,
    )
    return np.array(out), limited
