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

The controller allocates its work arrays once; a step costs about 25 us (about
21 us for the earlier position-target servo).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
import numpy.typing as npt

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


class CartesianVelocityController:
    """TCP linear-velocity controller for a 7-joint arm driven by position actuators.

    ``model``: the compiled scene; ``site``: the TCP site; ``joints``: the 7 arm hinge
    joints (their qpos/dofs must be the model's first 7); ``actuators``: their
    position actuators (same order, the model's first 7). State kept here: the joint
    targets ``q_ref`` (rad, (7,)), the last joint velocity command ``qdot``
    (rad/s, (7,)), the held TCP orientation ``quat_ref`` (w, x, y, z, base frame) and
    the rest posture ``q_rest`` (rad, (7,)).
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
        tau = cfg.servo_time_constant_s
        self._inv_tau = 1.0 / tau
        # ctrl = q + c_v * v + c_err * (qc - v) + c_merr * (M (qc - v)), per joint.
        self._c_v: FloatArray = kv / kp
        self._c_err: FloatArray = kv * model.opt.timestep / (tau * kp)
        self._c_merr: FloatArray = 1.0 / (tau * kp)
        self._inv_hold = 1.0 / cfg.hold_time_constant_s
        self._k_pos = float(cfg.position_gain_per_s)
        self._r_pos = float(cfg.position_windup_m)
        if not (self._k_pos >= 0.0 and self._r_pos >= 0.0):
            raise ValueError("position_gain_per_s and position_windup_m must be >= 0")
        lo = cfg.workspace_lo_m or (-math.inf,) * 3
        hi = cfg.workspace_hi_m or (math.inf,) * 3
        if len(lo) != 3 or len(hi) != 3 or not all(a < b for a, b in zip(lo, hi, strict=True)):
            raise ValueError(f"workspace box must be 3 lo < hi values, got {lo}, {hi}")
        self._box_lo = [float(v) for v in lo]
        self._box_hi = [float(v) for v in hi]
        #: Held TCP reference position (m, base frame, (3,)): see the module docstring.
        self.p_ref: FloatArray = np.zeros(3)
        #: The TCP velocity command after the acceleration limit (m/s, base frame, (3,))
        #: and the TCP's expected velocity under it alone (first-order model, m/s).
        self._u_tcp = [0.0, 0.0, 0.0]
        self._v_tcp_model = [0.0, 0.0, 0.0]
        self._hold_speed2 = cfg.hold_speed_m_s**2

        limited = model.jnt_limited[jids].astype(bool)
        #: Joint ranges of the model (rad, (7, 2)); +-inf for unlimited joints.
        self.joint_range: FloatArray = np.where(
            limited[:, None], model.jnt_range[jids], np.array([-np.inf, np.inf])
        )
        #: Which arm joints have limits ((7,) bool).
        self.joint_limited: npt.NDArray[np.bool_] = limited
        margin = cfg.limit_margin_rad
        self._limited_idx = [i for i in range(n) if limited[i]]
        self._lo = [float(v) + margin for v in self.joint_range[:, 0]]
        self._hi = [float(v) - margin for v in self.joint_range[:, 1]]
        self._caps = [float(c) for c in cfg.speed_caps_rad_s]
        self._max_cap = max(self._caps)
        self._inv_zone = 1.0 / cfg.limit_zone_rad

        self._jac = np.zeros((6, model.nv))
        self._jacp = self._jac[:3]
        self._jacr = self._jac[3:]
        self._J = self._jac[:, :n]  # view: the arm's columns
        self._Jp = self._jac[:3, :n]  # view: the arm's linear rows
        self._err_nv = np.zeros(model.nv)  # velocity error, zero beyond the arm's dofs
        self._Merr_nv = np.zeros(model.nv)
        self._err = self._err_nv[:n]
        self._Merr = self._Merr_nv[:n]
        self._uw_in = np.zeros((2, n))
        self._uw_in_t = self._uw_in.T
        #: The arm's expected joint velocity under the command alone (rad/s, (7,)).
        self._v_model = np.zeros(n)
        self._views_of: mujoco.MjData | None = None
        self._view_tuple = (self._v_model,) * 4
        self._qn = np.zeros(n)
        self._A = np.zeros((6, 6))
        self._A_diag = self._A.reshape(-1)[::7]  # view of the diagonal
        self._lambda2 = cfg.damping**2
        self._e = np.zeros(6)
        self._e_lin = self._e[:3]
        self._e_rot = self._e[3:]
        self._y = np.zeros(6)
        self._quat = np.zeros(4)
        self._quat_neg = np.zeros(4)
        self._quat_err = np.zeros(4)
        self._rot_err = np.zeros(3)
        self._tmp = np.zeros(n)
        self.quat_ref: FloatArray = np.array([1.0, 0.0, 0.0, 0.0])
        self.q_ref: FloatArray = np.zeros(n)
        self.q_rest: FloatArray = np.zeros(n)
        #: Joint velocity command of the last step after all limits (rad/s, (7,)); row 0 of
        #: a (2, 7) buffer whose row 1 is q_ref - q, for one product with the Jacobian.
        self.qdot: FloatArray = self._uw_in[0]
        #: TCP velocity the last step commanded after the speed caps and limit ramps:
        #: ``last_scale * v_ee_base`` (m/s, base frame, (3,)); exactly zero for a zero
        #: command. (The acceleration limit smooths how the arm gets there; it is not
        #: counted as a change of the command.)
        self.v_commanded: FloatArray = np.zeros(3)
        #: Uniform scale the last step's speed caps / limit ramps applied (1 = none bound).
        self.last_scale: float = 1.0
        #: Manipulability sqrt(det(J J^T + lambda0^2 I)) at the last step.
        self.last_manipulability: float = 0.0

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
        v_tcp = (self._Jp @ data.qvel[:7]).tolist()
        self._u_tcp = [0.0, 0.0, 0.0]
        self._v_tcp_model = v_tcp
        self.v_commanded[:] = 0.0
        self.last_scale = 1.0
        data.ctrl[:7] = self.q_ref

    def _views(self, data: mujoco.MjData) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The arm's qpos, qvel, ctrl and the TCP's xmat in ``data`` (views, made once)."""
        if self._views_of is not data:
            self._view_tuple = (
                data.qpos[:7],
                data.qvel[:7],
                data.ctrl[:7],
                data.site_xmat[self._site_id],
            )
            self._views_of = data
        return self._view_tuple

    def _limit_scale(self, qd: list[float], ql: list[float], scale: float) -> float:
        """Shrink ``scale`` so each joint's speed into its limit obeys the ramp."""
        for i in self._limited_idx:
            x = qd[i]
            if x > 0.0:
                room = self._hi[i] - ql[i]
            elif x < 0.0:
                room = ql[i] - self._lo[i]
                x = -x
            else:
                continue
            allowed = self._caps[i] * min(1.0, max(0.0, room * self._inv_zone))
            if x * scale > allowed:
                scale = allowed / x
        return scale

    def step(
        self, model: mujoco.MjModel, data: mujoco.MjData, v_ee_base: FloatArray, dt: float
    ) -> FloatArray:
        """One control step: TCP velocity ``v_ee_base`` (m/s, base frame, (3,)) for ``dt`` s.

        Uses the kinematics in ``data`` (fresh after ``mj_step1``), updates ``q_ref``
        and ``qdot`` and writes the arm's ``data.ctrl``. Returns ``v_commanded``
        (m/s, base frame, (3,); an internal buffer - copy it to keep it).
        """
        cfg = self.config
        if dt * self._max_cap * self._inv_zone >= 1.0:
            raise ValueError(f"dt={dt} s is too long for the joint-limit ramp")
        sid = self._site_id
        # Orientation error, base frame: rotation vector of quat_ref * conj(quat).
        qm, vm, ctrl, xmat = self._views(data)
        mujoco.mju_mat2Quat(self._quat, xmat)
        mujoco.mju_negQuat(self._quat_neg, self._quat)
        mujoco.mju_mulQuat(self._quat_err, self.quat_ref, self._quat_neg)
        mujoco.mju_quat2Vel(self._rot_err, self._quat_err, 1.0)
        e = self._e
        e_lin = self._e_lin
        np.multiply(self._rot_err, cfg.rotation_gain_per_s, out=self._e_rot)
        # The Cartesian hold: w = k_pos * (p_ref - p), capped at c = max(|v|,
        # hold_speed_m_s), has priority; the command is scaled by s_v in [0, 1] so that
        # |s_v v + w| <= c. An axis on which p_ref is at its windup bound in the
        # command's direction is blocked (pressed on the table): its command is dropped
        # and only the hold presses, so pushing into an obstacle cannot build a force
        # that the contact turns into motion along other axes.
        px, py, pz = data.site_xpos[sid].tolist()
        pr = self.p_ref
        rx, ry, rz = pr.tolist()
        kp_ = self._k_pos
        wx, wy, wz = kp_ * (rx - px), kp_ * (ry - py), kp_ * (rz - pz)
        vx, vy, vz = (float(c) for c in v_ee_base)
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        c2 = max(speed * speed, self._hold_speed2)
        kr = 0.999 * kp_ * self._r_pos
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
        e_lin[0] = vx + wx
        e_lin[1] = vy + wy
        e_lin[2] = vz + wz

        # A = J J^T + lambda^2 I, Cholesky-factored in place; more damping near singularities.
        mujoco.mj_jacSite(model, data, self._jacp, self._jacr, sid)
        J = self._J
        A = self._A
        np.matmul(J, J.T, out=A)
        A_diag = self._A_diag
        A_diag += self._lambda2
        mujoco.mju_cholFactor(A, 0.0)
        d = A_diag.tolist()
        w = d[0] * d[1] * d[2] * d[3] * d[4] * d[5]
        self.last_manipulability = w
        if w < cfg.manipulability_threshold:
            blend = 1.0 - w / cfg.manipulability_threshold
            np.matmul(J, J.T, out=A)
            A_diag += self._lambda2 + (cfg.singular_damping * blend) ** 2
            mujoco.mju_cholFactor(A, 0.0)

        # Null-space posture term, proportional to the commanded speed.
        k_null = cfg.nullspace_gain_per_s * min(1.0, speed / cfg.nominal_speed_m_s)
        if k_null > 0.0:
            qn = self._qn
            np.subtract(self.q_rest, self.q_ref, out=qn)
            qn *= k_null
            e -= J @ qn
            mujoco.mju_cholSolve(self._y, A, e)
            qdot = J.T @ self._y
            qdot += qn
        else:
            mujoco.mju_cholSolve(self._y, A, e)
            qdot = J.T @ self._y

        # Uniform scale for the speed caps and the joint-limit ramps, then the
        # acceleration limit (plain floats: for 7 numbers several times faster than numpy).
        q = self.q_ref
        qd = qdot.tolist()
        ql = q.tolist()
        scale = 1.0
        for cap, x in zip(self._caps, qd, strict=True):
            if x * scale > cap:
                scale = cap / x
            elif -x * scale > cap:
                scale = -cap / x
        scale = self._limit_scale(qd, ql, scale)
        qprev = self.qdot.tolist()
        dv_max = 0.0
        for x, xp in zip(qd, qprev, strict=True):
            dv_max = max(dv_max, abs(scale * x - xp))
        a = 1.0
        if dv_max > cfg.accel_limit_rad_s2 * dt:
            a = cfg.accel_limit_rad_s2 * dt / dv_max
        # qdot <- qprev + a * (scale * qdot - qprev)
        qdot *= scale * a
        prev = self.qdot
        prev *= 1.0 - a
        prev += qdot
        if a < 1.0:  # the blend may ask slightly more of a limit than the ramp allows
            s2 = self._limit_scale(prev.tolist(), ql, 1.0)
            if s2 < 1.0:
                prev *= s2
                scale *= s2
        self.last_scale = scale
        qdot = prev  # == self.qdot, the command of this step
        # The TCP command after the acceleration limit (the same blend as qdot's).
        u = self._u_tcp
        sa = scale * a
        b = 1.0 - a
        u[0], u[1], u[2] = b * u[0] + sa * vx, b * u[1] + sa * vy, b * u[2] + sa * vz

        # The servo. Correction towards the held target q_ref (where the arm should be if
        # nothing but the command acted on it): corr = (q_ref - q) / T_hold, scaled by
        # s_corr so the TCP speed of qdot + s_corr * corr is at most that of qdot (or
        # hold_speed_m_s when slower): a disturbance is undone, never by a burst above
        # the commanded speed.
        dq_ref = self._uw_in[1]  # row 0 is qdot
        np.subtract(q, qm, out=dq_ref)
        ih = self._inv_hold
        ux, wx, uy, wy, uz, wz = (self._Jp @ self._uw_in_t).ravel().tolist()
        wx, wy, wz = wx * ih, wy * ih, wz * ih
        ww = wx * wx + wy * wy + wz * wz
        s_corr = 1.0
        if ww > 0.0:
            uu = ux * ux + uy * uy + uz * uz
            uw = ux * wx + uy * wy + uz * wz
            c2 = max(uu, self._hold_speed2)
            if uu + 2.0 * uw + ww > c2:  # s = 1 too fast: the largest s in [0, 1] that fits
                s_corr = (-uw + math.sqrt(max(0.0, uw * uw - ww * (uu - c2)))) / ww
                s_corr = min(1.0, max(0.0, s_corr))
        # Joint force for a uniform first-order response dv/dt = (qc - v) / tau with
        # qc = qdot + s_corr * corr (mass matrix M; the actuators' damping kv is taken
        # implicitly, as the integrator does), written as the position actuators' ctrl:
        # f = kp (ctrl - q) - kv v = (M + dt kv) (qc - v) / tau, so
        # ctrl = q + c_v v + c_err (qc - v) + c_merr M (qc - v).
        err = self._err
        tmp = self._tmp
        np.subtract(qdot, vm, out=err)
        if s_corr > 0.0:
            np.multiply(dq_ref, s_corr * ih, out=tmp)
            err += tmp
        mujoco.mj_mulM(model, data, self._Merr_nv, self._err_nv)
        np.multiply(self._c_merr, self._Merr, out=ctrl)
        np.multiply(self._c_err, err, out=tmp)
        ctrl += tmp
        np.multiply(self._c_v, vm, out=tmp)
        ctrl += tmp
        ctrl += qm

        # The held target follows the arm's expected motion under the command alone
        # (v_model: the same first-order response) and stays within windup_rad of the
        # measured joints: when the arm is blocked (pressed on the table), the target
        # stays with it and nothing winds up. Within the ramp a step covers at most
        # dt * cap / zone (< 2 % at 2 ms) of the room left, so the target does not pass
        # lo/hi through the command.
        k = dt * self._inv_tau
        vmod = self._v_model
        vmod *= 1.0 - k
        np.multiply(qdot, k, out=tmp)
        vmod += tmp
        np.multiply(vmod, dt, out=tmp)
        dq_ref += tmp
        w = cfg.windup_rad
        np.maximum(dq_ref, -w, out=dq_ref)
        np.minimum(dq_ref, w, out=dq_ref)
        np.add(qm, dq_ref, out=q)

        # The held TCP reference follows the TCP's expected motion under the command
        # alone (the same first-order response), stays within position_windup_m of the
        # measured TCP on each axis (Cartesian anti-windup: blocked, the arm is not
        # pressed harder and harder) and inside the box: pushed out of it, the hold
        # pulls the TCP back in.
        vt = self._v_tcp_model
        lo, hi, r = self._box_lo, self._box_hi, self._r_pos
        ref = [rx, ry, rz]
        meas = (px, py, pz)
        for i in range(3):
            vt[i] += k * (u[i] - vt[i])
            x = ref[i] + dt * vt[i]
            x = min(meas[i] + r, max(meas[i] - r, x))
            # Not told outwards on this axis: the reference may not go further out of
            # the box than it was (pushed out, the hold pulls the TCP back in; a TCP
            # told to leave the box, as the loop never does, still can).
            if u[i] <= 0.0:
                x = min(x, max(hi[i], ref[i]))
            if u[i] >= 0.0:
                x = max(x, min(lo[i], ref[i]))
            ref[i] = x
        pr[0], pr[1], pr[2] = ref
        np.multiply(v_ee_base, scale, out=self.v_commanded)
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
