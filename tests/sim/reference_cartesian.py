"""The Cartesian controller's step as plain numpy/Python: the reference for its compiled step.

The same maths as ``sim.cartesian.CartesianVelocityController`` (see that module's
docstring), written with numpy and MuJoCo's own quaternion and Cholesky routines, as
the controller was before its numerics were compiled. Test-only: the regression tests
drive both through the same commands and compare them step by step.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import mujoco
import numpy as np
import numpy.typing as npt

from sim.cartesian import ControllerConfig

FloatArray = npt.NDArray[np.float64]


class ReferenceCartesianController:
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
