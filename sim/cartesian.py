"""Cartesian velocity control of the TCP: translation commanded, orientation held.

Damped least squares on the arm's 6x7 site Jacobian (``mj_jacSite`` on the 7 arm
joints), with the orientation error to a held reference fed back, a null-space
posture term, joint-speed caps and joint-limit avoidance (both applied by scaling
the whole joint velocity uniformly, so the TCP keeps its direction), and a joint
acceleration limit. The result drives a velocity-level servo written through the
Gen3's position actuators.

Per control step (``CartesianVelocityController.step``), with ``J`` the 6x7
Jacobian at the measured configuration (rows: linear, angular; base frame):

    e      = [v_ee_base; k_rot * rotvec(R_ref R^T)]                      (6,) m/s, rad/s
    qdot_n = k_null * min(1, |v_ee_base| / v_nom) * (q_rest - q_ref)      (7,) rad/s
    qdot   = qdot_n + J^T (J J^T + lambda^2 I)^-1 (e - J qdot_n)           (7,) rad/s
    qdot  *= s    (s <= 1: the largest factor meeting the speed caps and limit ramps)
    qdot   = qdot_prev + a * (qdot - qdot_prev)   (a <= 1: acceleration limit)
    v_commanded = s * v_ee_base    (what the step reports as actually commanded)

The servo (why velocity-level): the arm must never move faster than it is told.
The earlier servo integrated ``qdot`` into joint targets that position actuators
tracked; whenever the arm lagged (every start, dial jump, reversal) the targets ran
ahead and the arm caught up faster than commanded (up to 40 % over ``v_max``), and
against an obstacle the targets wound up and released as a stick-slip. A
per-joint velocity servo alone still overshoots after direction changes (its joints
settle at different rates through the coupled inertia, so the TCP leaves the
straight path between two commands). So the force is chosen for the same
first-order response in every direction of joint space:

    qc  = qdot + s_c * (q_ref - q) / T_hold                        (7,) rad/s
    f   = (M + dt kv) (qc - dq) / tau      =>   dq' = dq + dt / tau * (qc - dq)

(``M`` the joint-space inertia from ``mj_mulM``, ``kv`` the actuators' damping, which
the implicitfast integrator applies implicitly, ``tau`` ``servo_time_constant_s``).
It is written as the actuators' ``ctrl = q + (f + kv dq) / kp``, so the actuators'
force limits still apply. Each joint velocity moves a fixed fraction of the way to
the command at each step, so the TCP velocity ``J dq`` is a convex mix of the
commands of the last steps and its speed cannot exceed the largest of them (up to
the change of ``J`` over ``tau``, contact forces and the actuators' force limits).

``q_ref`` is the held target: where the joints would be under the command alone
(integrating the model response ``v_model' = v_model + dt / tau (qdot - v_model)``),
kept within ``windup_rad`` of the measured joints. It holds the pose against loads
(a held object's weight) through the correction term, whose factor ``s_c`` keeps the
TCP speed of ``qc`` at most that of ``qdot`` (or ``hold_speed_m_s`` if slower), so
undoing a disturbance never means a burst above the command. When the arm is blocked
(pressed on the table), ``q_ref`` stays within ``windup_rad`` of it: nothing winds
up, and when the arm comes free it moves at the commanded velocity. Near a joint
limit the speed allowed *into* the limit ramps down linearly from the full cap at
``limit_margin + limit_zone`` from the limit to zero at ``limit_margin``, so
``q_ref`` does not come closer than ``limit_margin`` to a limit of the model through
the command.

The Cartesian hold (why): ``q_ref`` alone holds the pose only weakly (2 mrad), so in
contact the arm was pushed along directions it was told to keep still: a failed
grasp's closed gripper pressed on the table slid out through the box's +x face at
13 mm/s while the box rule commanded nothing in +x, and coasted for up to 274 ms
after a stale stop. So the TCP position is held too: ``p_ref`` (m, base frame)
integrates the TCP's expected motion under the command (the same first-order model),
stays within ``position_windup_m`` of the measured TCP on each axis (Cartesian
anti-windup) and, on each axis not commanded outwards, goes no further out of the
workspace box than it was, and the linear error becomes

    w   = k_pos * (p_ref - p),  |w| <= c = max(|v_ee_base|, hold_speed_m_s)
    e_lin = s_v * v_ee_base + w, s_v in [0, 1] the largest with |e_lin| <= c

The hold has priority over the command, and the total never exceeds ``c`` (the
loop's ``v_max``), so no command-induced overshoot returns. An axis whose ``p_ref``
is at its windup bound in the command's direction is blocked (the arm is pressed on
an obstacle): that axis's command is dropped and only the hold presses
(``k_pos * position_windup_m``, 40 mm/s of velocity error), so pushing into the
table does not build a force the contact turns into motion along the other axes.
Pushed out of the box, ``p_ref`` stays where it was and the hold pulls the TCP back
(a TCP told to leave the box, as the loop's box rule never does, still can). In
free space ``p_ref`` tracks the arm to a fraction of a millimetre and the hold does
nothing.

The step's numerics are compiled (numba, cached beside the module): two kernels
around MuJoCo's ``mj_jacSite`` and ``mj_mulM``, with the state in float64 arrays
allocated once, so a step is four native calls instead of some sixty small numpy
and MuJoCo calls on 3- to 7-vectors. A step costs about 5-6 us of CPU, a tenth of
the numpy form's 58 us measured beside it in the same run. The first controller
made in a process loads the compiled kernels (about 1.5 CPU s; 5 s when the cache
must be built).
"""

from __future__ import annotations

import logging
import math
import os
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast


def _numba_cache_dir() -> str | None:
    """Where the compiled kernels are cached when neither numba's own places can be written.

    numba caches beside this module (``sim/__pycache__``) or in the user's cache folder and
    refuses to import the kernels when it can write to neither (a read-only install with no
    writable home). Then a folder in the temporary directory is used (``NUMBA_CACHE_DIR``,
    which a deployment may also set itself); ``None`` when numba's own places will do.
    """
    if os.environ.get("NUMBA_CACHE_DIR"):
        return None
    here = Path(__file__).resolve().parent
    pycache = here / "__pycache__"
    if os.access(pycache if pycache.is_dir() else here, os.W_OK):
        return None
    home_cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    probe = home_cache
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if os.access(probe, os.W_OK):
        return None
    user = os.getuid() if hasattr(os, "getuid") else os.getpid()
    return str(Path(tempfile.gettempdir()) / f"soalab-numba-cache-{user}")


if (_cache_dir := _numba_cache_dir()) is not None:
    os.environ["NUMBA_CACHE_DIR"] = _cache_dir

import mujoco  # noqa: E402
import numba  # noqa: E402
import numpy as np  # noqa: E402
import numpy.typing as npt  # noqa: E402

_log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

#: Kinova Gen3 joint speed limits (rad/s): about 79.6 deg/s for the large actuators
#: (joints 1-4) and 69.9 deg/s for the small ones (joints 5-7).
GEN3_SPEED_CAPS_RAD_S = (1.39, 1.39, 1.39, 1.39, 1.22, 1.22, 1.22)


@dataclass(frozen=True)
class ControllerConfig:
    """Tuning of :class:`CartesianVelocityController`.

    ``speed_caps_rad_s``: joint speed caps (rad/s, 7 values). ``limit_margin_rad``:
    closest approach of the joint target to a joint limit (rad).
    ``limit_zone_rad``: width of the ramp before the margin in which the speed into
    the limit is reduced (rad). ``accel_limit_rad_s2``: largest change of the joint
    velocity command per second (rad/s^2, applied to the whole vector uniformly).
    ``damping``: DLS damping lambda (m or rad) away from singularities;
    ``singular_damping`` the extra lambda at a singularity, blended in below the
    manipulability ``manipulability_threshold``. ``rotation_gain_per_s``: feedback
    gain on the orientation error (1/s). ``nullspace_gain_per_s``: pull of the joint
    targets towards the rest posture in the Jacobian's null space (1/s) at speed
    ``nominal_speed_m_s`` and above; it scales with the commanded speed and vanishes
    when the TCP is told to stand still. ``windup_rad``: how far the held joint
    targets may be from the measured joints (rad), e.g. when the arm is blocked.
    ``servo_time_constant_s``: time constant of the servo's first-order velocity
    response (s). ``hold_time_constant_s``: time constant of the correction towards
    the held target (s; at least 4 x the servo's for a response without overshoot).
    ``hold_speed_m_s``: TCP speed the correction may reach when the command is slower
    (m/s); it also caps the Cartesian hold (below). ``position_gain_per_s``: gain of
    the Cartesian hold, the feedback of the TCP position error to the held TCP
    reference ``p_ref`` (1/s). ``position_windup_m``: how far ``p_ref`` may be from the
    measured TCP on each axis (m). ``workspace_lo_m`` / ``workspace_hi_m``: the box
    ``p_ref`` is kept in (m, base frame; None: unbounded).
    """

    speed_caps_rad_s: tuple[float, ...] = GEN3_SPEED_CAPS_RAD_S
    limit_margin_rad: float = 0.10
    limit_zone_rad: float = 0.15
    accel_limit_rad_s2: float = 20.0
    damping: float = 0.01
    singular_damping: float = 0.08
    manipulability_threshold: float = 0.01
    rotation_gain_per_s: float = 10.0
    nullspace_gain_per_s: float = 1.0
    nominal_speed_m_s: float = 0.1
    windup_rad: float = 0.002
    servo_time_constant_s: float = 0.008
    hold_time_constant_s: float = 0.04
    hold_speed_m_s: float = 0.1
    position_gain_per_s: float = 40.0
    position_windup_m: float = 0.001
    workspace_lo_m: tuple[float, float, float] | None = None
    workspace_hi_m: tuple[float, float, float] | None = None


# -- the compiled step ----------------------------------------------------------------
# The numerics of a step run in two compiled kernels around MuJoCo's own calls
# (``mj_jacSite`` before the first, ``mj_mulM`` between them): a step is then four
# native calls instead of some sixty small numpy and MuJoCo calls on 3- to 7-vectors.
# Their state lives in flat float64 arrays (the controller's public arrays are views
# into them); the index constants below name the slots.

# _par: the tuning, fixed at construction.
_P_CAP = 0  # (7,) joint speed caps, rad/s
_P_LO = 7  # (7,) lower joint limit + margin, rad
_P_HI = 14  # (7,) upper joint limit - margin, rad
_P_LIMITED = 21  # (7,) 1.0 where the joint has limits
_P_CV = 28  # (7,) servo coefficients c_v, c_err, c_merr (see the module docstring)
_P_CERR = 35
_P_CMERR = 42
_P_BOX_LO = 49  # (3,) the workspace box, m
_P_BOX_HI = 52
_P_KPOS = 55
_P_RPOS = 56
_P_HOLD2 = 57
_P_KROT = 58
_P_LAMBDA2 = 59
_P_MANIP = 60
_P_SING = 61
_P_KNULL = 62
_P_VNOM = 63
_P_ACCEL = 64
_P_INV_ZONE = 65
_P_INV_HOLD = 66
_P_INV_TAU = 67
_P_WINDUP = 68
_P_SIZE = 69

# _st: the state carried from step to step, and what a step reports.
_S_QREF = 0  # (7,) q_ref
_S_QDOT = 7  # (7,) qdot
_S_VMODEL = 14  # (7,) the arm's expected joint velocity under the command alone
_S_QREST = 21  # (7,) q_rest
_S_QUAT = 28  # (4,) quat_ref
_S_PREF = 32  # (3,) p_ref
_S_VCMD = 35  # (3,) v_commanded
_S_UTCP = 38  # (3,) the TCP command after the acceleration limit
_S_VTCP = 41  # (3,) the TCP's expected velocity under it alone
_S_SCALE = 44  # last_scale
_S_MANIP = 45  # last_manipulability
_S_SIZE = 46

# _wk: work values passed from the first kernel to the second.
_W_A = 0  # (36,) J J^T + lambda^2 I, then its Cholesky factor (lower triangle)
_W_E = 36  # (6,) the task-space error
_W_Y = 42  # (6,) (J J^T + lambda^2 I)^-1 e
_W_QD = 48  # (7,) the joint velocity before the limits
_W_DQREF = 55  # (7,) q_ref - q
_W_P = 62  # (3,) the measured TCP position
_W_SIZE = 65


@numba.njit(cache=True)
def _limit_scale(par: FloatArray, qd: FloatArray, o: int, st: FloatArray, scale: float) -> float:
    """Shrink ``scale`` so each joint's speed ``qd[o + i]`` into its limit obeys the ramp."""
    inv_zone = par[_P_INV_ZONE]
    for i in range(7):
        if par[_P_LIMITED + i] == 0.0:
            continue
        x = qd[o + i]
        if x > 0.0:
            room = par[_P_HI + i] - st[_S_QREF + i]
        elif x < 0.0:
            room = st[_S_QREF + i] - par[_P_LO + i]
            x = -x
        else:
            continue
        allowed = par[_P_CAP + i] * min(1.0, max(0.0, room * inv_zone))
        if x * scale > allowed:
            scale = allowed / x
    return scale


@numba.njit(cache=True)
def _chol_factor(a: FloatArray) -> None:
    """In-place Cholesky factor L (lower triangle, L L^T = A) of the 6x6 ``a[0:36]``."""
    for j in range(6):
        t = a[7 * j]
        for k in range(j):
            t -= a[6 * j + k] * a[6 * j + k]
        t = max(t, 0.0)
        d = math.sqrt(t)
        a[7 * j] = d
        inv = 1.0 / d
        for i in range(j + 1, 6):
            s = a[6 * i + j]
            for k in range(j):
                s -= a[6 * i + k] * a[6 * j + k]
            a[6 * i + j] = s * inv


@numba.njit(cache=True)
def _fill_jjt(a: FloatArray, jac: FloatArray, diag: float) -> None:
    """``a[0:36]`` = J J^T + diag * I for the arm's 6x7 Jacobian ``jac[:, :7]``."""
    for i in range(6):
        for j in range(i + 1):
            s = 0.0
            for k in range(7):
                s += jac[i, k] * jac[j, k]
            a[6 * i + j] = s
            a[6 * j + i] = s
        a[7 * i] += diag


@numba.njit(cache=True)
def _step_to_error(
    par: FloatArray,
    st: FloatArray,
    wk: FloatArray,
    qm: FloatArray,
    vm: FloatArray,
    xmat: FloatArray,
    xpos: FloatArray,
    jac: FloatArray,
    v_ee: FloatArray,
    err: FloatArray,
    dt: float,
) -> None:
    """First half of a step: everything up to the servo's velocity error ``err[:7]``.

    Updates qdot, last_scale, last_manipulability and the TCP command in ``st``.
    """
    # Orientation error, base frame: rotation vector of quat_ref * conj(quat).
    m0, m1, m2, m3, m4, m5, m6, m7, m8 = (
        xmat[0],
        xmat[1],
        xmat[2],
        xmat[3],
        xmat[4],
        xmat[5],
        xmat[6],
        xmat[7],
        xmat[8],
    )
    if m0 + m4 + m8 > 0.0:
        qw = 0.5 * math.sqrt(1.0 + m0 + m4 + m8)
        qx = 0.25 * (m7 - m5) / qw
        qy = 0.25 * (m2 - m6) / qw
        qz = 0.25 * (m3 - m1) / qw
    elif m0 > m4 and m0 > m8:
        qx = 0.5 * math.sqrt(1.0 + m0 - m4 - m8)
        qw = 0.25 * (m7 - m5) / qx
        qy = 0.25 * (m1 + m3) / qx
        qz = 0.25 * (m2 + m6) / qx
    elif m4 > m8:
        qy = 0.5 * math.sqrt(1.0 - m0 + m4 - m8)
        qw = 0.25 * (m2 - m6) / qy
        qx = 0.25 * (m1 + m3) / qy
        qz = 0.25 * (m5 + m7) / qy
    else:
        qz = 0.5 * math.sqrt(1.0 - m0 - m4 + m8)
        qw = 0.25 * (m3 - m1) / qz
        qx = 0.25 * (m2 + m6) / qz
        qy = 0.25 * (m5 + m7) / qz
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw / n, -qx / n, -qy / n, -qz / n  # the conjugate, normalised
    rw, rx, ry, rz = st[_S_QUAT], st[_S_QUAT + 1], st[_S_QUAT + 2], st[_S_QUAT + 3]
    ew = rw * qw - rx * qx - ry * qy - rz * qz
    ex = rw * qx + rx * qw + ry * qz - rz * qy
    ey = rw * qy - rx * qz + ry * qw + rz * qx
    ez = rw * qz + rx * qy - ry * qx + rz * qw
    sin_half = math.sqrt(ex * ex + ey * ey + ez * ez)
    if sin_half < 1e-15:
        ax, ay, az = 1.0, 0.0, 0.0
    else:
        ax, ay, az = ex / sin_half, ey / sin_half, ez / sin_half
    angle = 2.0 * math.atan2(sin_half, ew)
    if angle > math.pi:  # the shorter way round
        angle -= 2.0 * math.pi
    k_rot = par[_P_KROT]
    wk[_W_E + 3] = ax * angle * k_rot
    wk[_W_E + 4] = ay * angle * k_rot
    wk[_W_E + 5] = az * angle * k_rot

    # The Cartesian hold (see the module docstring): w = k_pos (p_ref - p), capped at
    # c = max(|v|, hold_speed_m_s), has priority; the command is scaled by s_v in [0, 1]
    # so that |s_v v + w| <= c; a blocked axis's command is dropped.
    px, py, pz = xpos[0], xpos[1], xpos[2]
    wk[_W_P], wk[_W_P + 1], wk[_W_P + 2] = px, py, pz
    kp_ = par[_P_KPOS]
    wx = kp_ * (st[_S_PREF] - px)
    wy = kp_ * (st[_S_PREF + 1] - py)
    wz = kp_ * (st[_S_PREF + 2] - pz)
    vx, vy, vz = v_ee[0], v_ee[1], v_ee[2]
    speed = math.sqrt(vx * vx + vy * vy + vz * vz)
    c2 = max(speed * speed, par[_P_HOLD2])
    kr = 0.999 * kp_ * par[_P_RPOS]
    if kr > 0.0:
        if (vx > 0.0 and wx >= kr) or (vx < 0.0 and wx <= -kr):
            vx = 0.0
        if (vy > 0.0 and wy >= kr) or (vy < 0.0 and wy <= -kr):
            vy = 0.0
        if (vz > 0.0 and wz >= kr) or (vz < 0.0 and wz <= -kr):
            vz = 0.0
    ww = wx * wx + wy * wy + wz * wz
    if ww > c2:
        f = math.sqrt(c2 / ww)
        wx, wy, wz, ww = wx * f, wy * f, wz * f, c2
    s_v = 1.0
    uu = vx * vx + vy * vy + vz * vz
    if uu > 0.0:
        uw = vx * wx + vy * wy + vz * wz
        if uu + 2.0 * uw + ww > c2:  # the largest s_v in [0, 1] that fits
            s_v = (-uw + math.sqrt(max(0.0, uw * uw - uu * (ww - c2)))) / uu
            s_v = min(1.0, max(0.0, s_v))
    vx, vy, vz = s_v * vx, s_v * vy, s_v * vz
    wk[_W_E] = vx + wx
    wk[_W_E + 1] = vy + wy
    wk[_W_E + 2] = vz + wz

    # A = J J^T + lambda^2 I, Cholesky-factored; more damping near singularities.
    a = wk[_W_A : _W_A + 36]
    lambda2 = par[_P_LAMBDA2]
    _fill_jjt(a, jac, lambda2)
    _chol_factor(a)
    w = a[0] * a[7] * a[14] * a[21] * a[28] * a[35]
    st[_S_MANIP] = w
    threshold = par[_P_MANIP]
    if w < threshold:
        blend = 1.0 - w / threshold
        sd = par[_P_SING] * blend
        _fill_jjt(a, jac, lambda2 + sd * sd)
        _chol_factor(a)

    # Null-space posture term, proportional to the commanded speed.
    k_null = par[_P_KNULL] * min(1.0, speed / par[_P_VNOM])
    qd = wk[_W_QD : _W_QD + 7]
    e = wk[_W_E : _W_E + 6]
    if k_null > 0.0:
        for i in range(7):
            qd[i] = (st[_S_QREST + i] - st[_S_QREF + i]) * k_null  # qn, for now
        for r in range(6):
            s = 0.0
            for k in range(7):
                s += jac[r, k] * qd[k]
            e[r] -= s
    # y = A^-1 e by the factor: L y' = e, then L^T y = y'.
    y = wk[_W_Y : _W_Y + 6]
    for i in range(6):
        s = e[i]
        for k in range(i):
            s -= a[6 * i + k] * y[k]
        y[i] = s / a[7 * i]
    for i in range(5, -1, -1):
        s = y[i]
        for k in range(i + 1, 6):
            s -= a[6 * k + i] * y[k]
        y[i] = s / a[7 * i]
    for k in range(7):
        s = 0.0
        for r in range(6):
            s += jac[r, k] * y[r]
        qd[k] = s + qd[k] if k_null > 0.0 else s

    # Uniform scale for the speed caps and the joint-limit ramps, then the
    # acceleration limit.
    scale = 1.0
    for i in range(7):
        x = qd[i]
        cap = par[_P_CAP + i]
        if x * scale > cap:
            scale = cap / x
        elif -x * scale > cap:
            scale = -cap / x
    scale = _limit_scale(par, qd, 0, st, scale)
    dv_max = 0.0
    for i in range(7):
        dv_max = max(dv_max, abs(scale * qd[i] - st[_S_QDOT + i]))
    a_acc = 1.0
    dv_allowed = par[_P_ACCEL] * dt
    if dv_max > dv_allowed:
        a_acc = dv_allowed / dv_max
    # qdot <- qprev + a * (scale * qdot - qprev)
    sa = scale * a_acc
    b = 1.0 - a_acc
    for i in range(7):
        st[_S_QDOT + i] = st[_S_QDOT + i] * b + qd[i] * sa
    if a_acc < 1.0:  # the blend may ask slightly more of a limit than the ramp allows
        s2 = _limit_scale(par, st, _S_QDOT, st, 1.0)
        if s2 < 1.0:
            for i in range(7):
                st[_S_QDOT + i] *= s2
            scale *= s2
    st[_S_SCALE] = scale
    # The TCP command after the acceleration limit (the same blend as qdot's).
    sa = scale * a_acc
    st[_S_UTCP] = b * st[_S_UTCP] + sa * vx
    st[_S_UTCP + 1] = b * st[_S_UTCP + 1] + sa * vy
    st[_S_UTCP + 2] = b * st[_S_UTCP + 2] + sa * vz

    # The servo's correction towards the held target, scaled by s_corr so the TCP
    # speed of qdot + s_corr * corr is at most that of qdot (or hold_speed_m_s).
    dq_ref = wk[_W_DQREF : _W_DQREF + 7]
    for i in range(7):
        dq_ref[i] = st[_S_QREF + i] - qm[i]
    ih = par[_P_INV_HOLD]
    ux = uy = uz = 0.0
    wx = wy = wz = 0.0
    for k in range(7):
        qk = st[_S_QDOT + k]
        dk = dq_ref[k]
        ux += jac[0, k] * qk
        uy += jac[1, k] * qk
        uz += jac[2, k] * qk
        wx += jac[0, k] * dk
        wy += jac[1, k] * dk
        wz += jac[2, k] * dk
    wx, wy, wz = wx * ih, wy * ih, wz * ih
    ww = wx * wx + wy * wy + wz * wz
    s_corr = 1.0
    if ww > 0.0:
        uu = ux * ux + uy * uy + uz * uz
        uw = ux * wx + uy * wy + uz * wz
        c2 = max(uu, par[_P_HOLD2])
        if uu + 2.0 * uw + ww > c2:  # s = 1 too fast: the largest s in [0, 1] that fits
            s_corr = (-uw + math.sqrt(max(0.0, uw * uw - ww * (uu - c2)))) / ww
            s_corr = min(1.0, max(0.0, s_corr))
    # The velocity error qc - v of the servo, qc = qdot + s_corr * corr.
    g = s_corr * ih
    for i in range(7):
        x = st[_S_QDOT + i] - vm[i]
        if s_corr > 0.0:
            x += dq_ref[i] * g
        err[i] = x


@numba.njit(cache=True)
def _step_from_force(
    par: FloatArray,
    st: FloatArray,
    wk: FloatArray,
    qm: FloatArray,
    vm: FloatArray,
    ctrl: FloatArray,
    err: FloatArray,
    merr: FloatArray,
    v_ee: FloatArray,
    dt: float,
) -> None:
    """Second half of a step, given ``merr`` = M err: ctrl, q_ref, p_ref, v_commanded."""
    # ctrl = q + c_v v + c_err (qc - v) + c_merr M (qc - v)
    for i in range(7):
        ctrl[i] = (
            par[_P_CMERR + i] * merr[i] + par[_P_CERR + i] * err[i] + par[_P_CV + i] * vm[i]
        ) + qm[i]
    # The held target follows the arm's expected motion under the command alone and
    # stays within windup_rad of the measured joints.
    k = dt * par[_P_INV_TAU]
    w = par[_P_WINDUP]
    for i in range(7):
        vmod = st[_S_VMODEL + i] * (1.0 - k) + st[_S_QDOT + i] * k
        st[_S_VMODEL + i] = vmod
        d = wk[_W_DQREF + i] + vmod * dt
        d = max(d, -w)
        d = min(d, w)
        st[_S_QREF + i] = qm[i] + d
    # The held TCP reference: the TCP's expected motion under the command alone, within
    # position_windup_m of the measured TCP on each axis and inside the box.
    r = par[_P_RPOS]
    for i in range(3):
        u = st[_S_UTCP + i]
        vt = st[_S_VTCP + i]
        vt += k * (u - vt)
        st[_S_VTCP + i] = vt
        ref = st[_S_PREF + i]
        meas = wk[_W_P + i]
        x = ref + dt * vt
        x = min(meas + r, max(meas - r, x))
        # Not told outwards on this axis: the reference may not go further out of the
        # box than it was (pushed out, the hold pulls the TCP back in).
        if u <= 0.0:
            x = min(x, max(par[_P_BOX_HI + i], ref))
        if u >= 0.0:
            x = max(x, min(par[_P_BOX_LO + i], ref))
        st[_S_PREF + i] = x
    scale = st[_S_SCALE]
    for i in range(3):
        st[_S_VCMD + i] = v_ee[i] * scale


_kernels_loaded = False
#: The numba type of the vectors a step passes its kernels.
_F64_VECTOR = numba.typeof(np.zeros(3))


def _entry_point(kernel: Any, *args: object) -> Callable[..., None]:
    """The compiled function behind ``kernel`` for the types of ``args``, or ``kernel``.

    Called directly, it skips the dispatcher's resolution of the arguments' types (a
    third of a kernel call's cost), and it checks nothing: a caller must pass exactly
    these types. Without it (another numba), the dispatcher itself.
    """
    try:
        entry: Callable[..., None] = kernel.overloads[
            tuple(numba.typeof(a) for a in args)
        ].entry_point
    except (AttributeError, KeyError, TypeError):
        return cast("Callable[..., None]", kernel)
    return entry


#: The kernels as the controller's step calls them: their compiled functions for the step's
#: argument types (C-contiguous float64 arrays, 2-D for the Jacobian, and a float), set by
#: ``load_kernels``.
_step_to_error_fast: Callable[..., None] = _step_to_error
_step_from_force_fast: Callable[..., None] = _step_from_force


def load_kernels() -> None:
    """Compile (or load from the cache) both kernels for the types a step passes them.

    Done once per process when the first controller is made, so that its cost (about
    1.5 CPU s from the cache) falls on the set-up and not on a control tick.
    """
    global _kernels_loaded, _step_to_error_fast, _step_from_force_fast  # noqa: PLW0603
    if _kernels_loaded:
        return
    par = np.zeros(_P_SIZE)
    par[_P_VNOM] = par[_P_INV_ZONE] = par[_P_INV_HOLD] = par[_P_INV_TAU] = 1.0
    st = np.zeros(_S_SIZE)
    st[_S_QUAT] = 1.0
    wk = np.zeros(_W_SIZE)
    jac = np.zeros((6, 7))
    jac[:, :6] = np.eye(6)
    x7, v3, xmat = np.zeros(7), np.zeros(3), np.eye(3).reshape(-1)
    args1 = (par, st, wk, x7, x7, xmat, v3, jac, v3, np.zeros(7), 0.002)
    args2 = (par, st, wk, x7, x7, np.zeros(7), x7, x7, v3, 0.002)
    _step_to_error(*args1)
    _step_from_force(*args2)
    _step_to_error_fast = _entry_point(_step_to_error, *args1)
    _step_from_force_fast = _entry_point(_step_from_force, *args2)
    _kernels_loaded = True


class CartesianVelocityController:
    """TCP linear-velocity controller for a 7-joint arm driven by position actuators.

    ``model``: the compiled scene; ``site``: the TCP site; ``joints``: the 7 arm hinge
    joints (their qpos/dofs must be the model's first 7); ``actuators``: their
    position actuators (same order, the model's first 7). State kept here: the joint
    targets ``q_ref`` (rad, (7,)), the last joint velocity command ``qdot``
    (rad/s, (7,)), the held TCP orientation ``quat_ref`` (w, x, y, z, base frame) and
    the rest posture ``q_rest`` (rad, (7,)). These arrays are the controller's own
    state: write into them (``c.quat_ref[:] = ...``), do not rebind them.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        *,
        site: str,
        joints: Sequence[str],
        actuators: Sequence[str],
        config: ControllerConfig | None = None,
    ) -> None:
        self.config = config or ControllerConfig()
        cfg = self.config
        n = len(joints)
        if n != 7 or len(actuators) != n or len(cfg.speed_caps_rad_s) != n:
            raise ValueError("expected 7 arm joints, 7 actuators and 7 speed caps")
        self._model = model
        self._site_id = int(model.site(site).id)
        jids = [int(model.joint(j).id) for j in joints]
        qpos_adr = [int(model.jnt_qposadr[j]) for j in jids]
        dof_adr = [int(model.jnt_dofadr[j]) for j in jids]
        act_ids = [int(model.actuator(a).id) for a in actuators]
        if qpos_adr != list(range(n)) or dof_adr != list(range(n)) or act_ids != list(range(n)):
            raise ValueError("the arm joints and actuators must be the model's first 7")
        kp = model.actuator_gainprm[:n, 0]
        kv = -model.actuator_biasprm[:n, 2]
        if not (np.all(kp > 0) and np.all(kv >= 0)):
            raise ValueError("the arm actuators must be position servos (kp > 0, kv >= 0)")
        if model.opt.integrator != mujoco.mjtIntegrator.mjINT_IMPLICITFAST:
            raise ValueError("the servo's force law assumes the implicitfast integrator")
        k_pos = float(cfg.position_gain_per_s)
        r_pos = float(cfg.position_windup_m)
        if not (k_pos >= 0.0 and r_pos >= 0.0):
            raise ValueError("position_gain_per_s and position_windup_m must be >= 0")
        lo = cfg.workspace_lo_m or (-math.inf,) * 3
        hi = cfg.workspace_hi_m or (math.inf,) * 3
        if len(lo) != 3 or len(hi) != 3 or not all(a < b for a, b in zip(lo, hi, strict=True)):
            raise ValueError(f"workspace box must be 3 lo < hi values, got {lo}, {hi}")

        limited = model.jnt_limited[jids].astype(bool)
        #: Joint ranges of the model (rad, (7, 2)); +-inf for unlimited joints.
        self.joint_range: FloatArray = np.where(
            limited[:, None], model.jnt_range[jids], np.array([-np.inf, np.inf])
        )
        #: Which arm joints have limits ((7,) bool).
        self.joint_limited: npt.NDArray[np.bool_] = limited
        margin = cfg.limit_margin_rad
        self._max_cap = max(float(c) for c in cfg.speed_caps_rad_s)
        self._inv_zone = 1.0 / cfg.limit_zone_rad

        tau = cfg.servo_time_constant_s
        par = np.zeros(_P_SIZE)
        par[_P_CAP : _P_CAP + 7] = cfg.speed_caps_rad_s
        # Unlimited joints get finite placeholders; the kernels skip them.
        par[_P_LO : _P_LO + 7] = np.where(limited, self.joint_range[:, 0] + margin, 0.0)
        par[_P_HI : _P_HI + 7] = np.where(limited, self.joint_range[:, 1] - margin, 0.0)
        par[_P_LIMITED : _P_LIMITED + 7] = limited
        # ctrl = q + c_v * v + c_err * (qc - v) + c_merr * (M (qc - v)), per joint.
        par[_P_CV : _P_CV + 7] = kv / kp
        par[_P_CERR : _P_CERR + 7] = kv * model.opt.timestep / (tau * kp)
        par[_P_CMERR : _P_CMERR + 7] = 1.0 / (tau * kp)
        par[_P_BOX_LO : _P_BOX_LO + 3] = lo
        par[_P_BOX_HI : _P_BOX_HI + 3] = hi
        par[_P_KPOS] = k_pos
        par[_P_RPOS] = r_pos
        par[_P_HOLD2] = cfg.hold_speed_m_s**2
        par[_P_KROT] = cfg.rotation_gain_per_s
        par[_P_LAMBDA2] = cfg.damping**2
        par[_P_MANIP] = cfg.manipulability_threshold
        par[_P_SING] = cfg.singular_damping
        par[_P_KNULL] = cfg.nullspace_gain_per_s
        par[_P_VNOM] = cfg.nominal_speed_m_s
        par[_P_ACCEL] = cfg.accel_limit_rad_s2
        par[_P_INV_ZONE] = self._inv_zone
        par[_P_INV_HOLD] = 1.0 / cfg.hold_time_constant_s
        par[_P_INV_TAU] = 1.0 / tau
        par[_P_WINDUP] = cfg.windup_rad
        self._par = par
        self._st = st = np.zeros(_S_SIZE)
        self._wk = np.zeros(_W_SIZE)

        self._jac = np.zeros((6, model.nv))
        self._jacp = self._jac[:3]
        self._jacr = self._jac[3:]
        self._err_nv = np.zeros(model.nv)  # velocity error, zero beyond the arm's dofs
        self._Merr_nv = np.zeros(model.nv)
        self._kernel_args = (self._par, st, self._wk, self._jac, self._err_nv, self._Merr_nv)
        self._bound_to: mujoco.MjData | None = None
        self._bound = (self._err_nv,) * 5
        self._checked_dt = math.nan

        #: Held TCP orientation (w, x, y, z, base frame, (4,)).
        self.quat_ref: FloatArray = st[_S_QUAT : _S_QUAT + 4]
        self.quat_ref[0] = 1.0
        #: Held joint targets (rad, (7,)): see the module docstring.
        self.q_ref: FloatArray = st[_S_QREF : _S_QREF + 7]
        #: Null-space rest posture (rad, (7,)).
        self.q_rest: FloatArray = st[_S_QREST : _S_QREST + 7]
        #: Held TCP reference position (m, base frame, (3,)): see the module docstring.
        self.p_ref: FloatArray = st[_S_PREF : _S_PREF + 3]
        #: Joint velocity command of the last step after all limits (rad/s, (7,)).
        self.qdot: FloatArray = st[_S_QDOT : _S_QDOT + 7]
        #: The arm's expected joint velocity under the command alone (rad/s, (7,)).
        self._v_model = st[_S_VMODEL : _S_VMODEL + 7]
        #: The TCP velocity command after the acceleration limit (m/s, base frame, (3,))
        #: and the TCP's expected velocity under it alone (first-order model, m/s).
        self._u_tcp = st[_S_UTCP : _S_UTCP + 3]
        self._v_tcp_model = st[_S_VTCP : _S_VTCP + 3]
        #: TCP velocity the last step commanded after the speed caps and limit ramps:
        #: ``last_scale * v_ee_base`` (m/s, base frame, (3,)); exactly zero for a zero
        #: command. (The acceleration limit smooths how the arm gets there; it is not
        #: counted as a change of the command.)
        self.v_commanded: FloatArray = st[_S_VCMD : _S_VCMD + 3]
        st[_S_SCALE] = 1.0
        load_kernels()

    @property
    def last_scale(self) -> float:
        """Uniform scale the last step's speed caps / limit ramps applied (1 = none bound)."""
        return float(self._st[_S_SCALE])

    @property
    def last_manipulability(self) -> float:
        """Manipulability sqrt(det(J J^T + lambda0^2 I)) at the last step."""
        return float(self._st[_S_MANIP])

    def reset(self, data: mujoco.MjData, *, q_rest: FloatArray | None = None) -> None:
        """Hold the current pose: targets = measured joints, orientation ref = current TCP.

        ``data`` must have fresh kinematics (``mj_forward`` or ``mj_step1`` done).
        ``q_rest`` (rad, (7,)) is the null-space rest posture; default: current joints.
        Writes the arm's ``data.ctrl``.
        """
        self.q_ref[:] = data.qpos[:7]
        self.q_rest[:] = self.q_ref if q_rest is None else q_rest
        mujoco.mju_mat2Quat(self.quat_ref, data.site_xmat[self._site_id])
        self.qdot[:] = 0.0
        self._v_model[:] = data.qvel[:7]
        self.p_ref[:] = data.site_xpos[self._site_id]
        # The TCP's current velocity (m/s, base frame): the hold's model starts from it.
        mujoco.mj_jacSite(self._model, data, self._jacp, self._jacr, self._site_id)
        self._u_tcp[:] = 0.0
        self._v_tcp_model[:] = self._jac[:3, :7] @ data.qvel[:7]
        self.v_commanded[:] = 0.0
        self._st[_S_SCALE] = 1.0
        data.ctrl[:7] = self.q_ref

    def _bind(self, data: mujoco.MjData) -> None:
        """Make the views into ``data`` a step passes on (once per ``data``)."""
        sid = self._site_id
        bound = (
            data.qpos[:7],
            data.qvel[:7],
            data.ctrl[:7],
            data.site_xmat[sid],
            data.site_xpos[sid],
        )
        # The kernels are called without their dispatcher: only the type they were built for.
        if any(numba.typeof(a) != _F64_VECTOR for a in bound):
            raise TypeError("MjData's arrays are not C-contiguous float64 vectors")
        self._bound = bound
        self._bound_to = data

    def step(
        self, model: mujoco.MjModel, data: mujoco.MjData, v_ee_base: FloatArray, dt: float
    ) -> FloatArray:
        """One control step: TCP velocity ``v_ee_base`` (m/s, base frame, (3,)) for ``dt`` s.

        Uses the kinematics in ``data`` (fresh after ``mj_step1``), updates ``q_ref``
        and ``qdot`` and writes the arm's ``data.ctrl``. Returns ``v_commanded``
        (m/s, base frame, (3,); an internal buffer - copy it to keep it).
        """
        # One array type for the kernels (a list or a strided view would compile anew).
        v = np.ascontiguousarray(v_ee_base, dtype=np.float64)
        if v.shape != (3,) or not v.flags.aligned:
            raise ValueError(f"v_ee_base must be a 3-vector, got shape {v.shape}")
        return self.step_contiguous(model, data, v, dt)

    def step_contiguous(
        self, model: mujoco.MjModel, data: mujoco.MjData, v_ee_base: FloatArray, dt: float
    ) -> FloatArray:
        """``step`` for a ``v_ee_base`` that is already a C-contiguous float64 (3,) array.

        The twin's own buffers are: it saves the conversion a step would make. Nothing
        checks the array (the kernels are called without their dispatcher): pass only
        such an array.
        """
        if dt != self._checked_dt:
            if dt * self._max_cap * self._inv_zone >= 1.0:
                raise ValueError(f"dt={dt} s is too long for the joint-limit ramp")
            self._checked_dt = dt
        if data is not self._bound_to:
            self._bind(data)
        qm, vm, ctrl, xmat, xpos = self._bound
        par, st, wk, jac, err, merr = self._kernel_args
        mujoco.mj_jacSite(model, data, self._jacp, self._jacr, self._site_id)
        _step_to_error_fast(par, st, wk, qm, vm, xmat, xpos, jac, v_ee_base, err, dt)
        mujoco.mj_mulM(model, data, merr, err)
        _step_from_force_fast(par, st, wk, qm, vm, ctrl, err, merr, v_ee_base, dt)
        return self.v_commanded


def solve_ik(
    model: mujoco.MjModel,
    p_target_base: FloatArray,
    quat_target_base: FloatArray,
    q_init: FloatArray,
    *,
    site: str = "tcp",
    q_rest: FloatArray | None = None,
    margin_rad: float = 0.10,
    iterations: int = 2000,
    tolerance: float = 1e-10,
) -> tuple[FloatArray, float]:
    """Offline IK for the arm: joint angles putting ``site`` at a pose (not for the loop).

    ``p_target_base`` (m, (3,)) and ``quat_target_base`` (w, x, y, z) in the base
    frame; ``q_init`` (rad, (7,)) the seed; ``q_rest`` (rad, (7,)) a null-space
    posture to stay close to (default: the seed). The arm's joints are assumed to be
    the model's first 7 dofs; joints stay ``margin_rad`` inside their limits.
    Returns ``(q, error)`` with ``q`` (rad, (7,)) and the final 6-D error norm
    (m and rad combined).
    """
    data = mujoco.MjData(model)
    sid = int(model.site(site).id)
    q = np.array(q_init, dtype=float)
    rest = q.copy() if q_rest is None else np.asarray(q_rest, dtype=float)
    limited = model.jnt_limited[:7].astype(bool)
    lo = np.where(limited, model.jnt_range[:7, 0] + margin_rad, -np.inf)
    hi = np.where(limited, model.jnt_range[:7, 1] - margin_rad, np.inf)
    jacp = np.zeros((3, model.nv))
    jacr = np.zeros((3, model.nv))
    quat = np.zeros(4)
    quat_neg = np.zeros(4)
    quat_err = np.zeros(4)
    rot = np.zeros(3)
    err = np.inf
    for _ in range(iterations):
        data.qpos[:7] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mju_mat2Quat(quat, data.site_xmat[sid])
        mujoco.mju_negQuat(quat_neg, quat)
        mujoco.mju_mulQuat(quat_err, np.asarray(quat_target_base, dtype=float), quat_neg)
        mujoco.mju_quat2Vel(rot, quat_err, 1.0)
        e = np.concatenate([np.asarray(p_target_base, dtype=float) - data.site_xpos[sid], rot])
        err = float(np.linalg.norm(e))
        if err < tolerance:
            break
        mujoco.mj_jacSite(model, data, jacp, jacr, sid)
        J = np.vstack([jacp[:, :7], jacr[:, :7]])
        A = J @ J.T + 1e-6 * np.eye(6)
        qn = (0.1 * min(1.0, 100.0 * err)) * (rest - q)  # fades out near convergence
        dq = qn + J.T @ np.linalg.solve(A, e - J @ qn)
        step = min(1.0, 0.1 / float(np.max(np.abs(dq))))
        q = np.clip(q + step * dq, lo, hi)
    return q, err
