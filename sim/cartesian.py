"""Cartesian velocity control of the TCP: translation commanded, orientation held.

Damped least squares on the arm's 6x7 site Jacobian (``mj_jacSite`` on the 7 arm
joints), with the orientation error to a held reference fed back, a null-space
posture term, joint-speed caps and joint-limit avoidance (both applied by scaling
the whole joint velocity uniformly, so the TCP keeps its direction), and a joint
acceleration limit. The result is integrated into joint targets for the Gen3's
position actuators.

Per control step (``CartesianVelocityController.step``), with ``J`` the 6x7
Jacobian at the measured configuration (rows: linear, angular; base frame):

    e      = [v_ee_base; k_rot * rotvec(R_ref R^T)]                      (6,) m/s, rad/s
    qdot_n = k_null * min(1, |v_ee_base| / v_nom) * (q_rest - q_ref)      (7,) rad/s
    qdot   = qdot_n + J^T (J J^T + lambda^2 I)^-1 (e - J qdot_n)           (7,) rad/s
    qdot  *= s    (s <= 1: the largest factor meeting the speed caps and limit ramps)
    qdot   = qdot_prev + a * (qdot - qdot_prev)   (a <= 1: acceleration limit)
    q_ref += qdot * dt;  ctrl = q_ref + (kv / kp) * qdot
    v_commanded = s * v_ee_base    (what the step reports as actually commanded)

``lambda`` grows near singular configurations (adaptive damping on the
manipulability sqrt(det(J J^T)), read off the Cholesky factor for free).
``q_ref`` (the integrated joint target) is what the position actuators track; the
``kv/kp`` lead cancels the actuators' velocity damping so the arm follows the
moving target without lag. Near a joint limit the speed allowed *into* the limit
ramps down linearly from the full cap at ``limit_margin + limit_zone`` from the
limit to zero at ``limit_margin``, so ``q_ref`` never comes closer than
``limit_margin`` to a limit of the model.

The controller allocates its work arrays once; a step costs about 20 us.
"""

from __future__ import annotations

import logging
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
    when the TCP is told to stand still. ``windup_rad``: how far the joint targets
    may run ahead of the measured joints (rad) when the arm is blocked.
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
    windup_rad: float = 0.05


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
        self._site_id = int(model.site(site).id)
        jids = [int(model.joint(j).id) for j in joints]
        qpos_adr = [int(model.jnt_qposadr[j]) for j in jids]
        dof_adr = [int(model.jnt_dofadr[j]) for j in jids]
        act_ids = [int(model.actuator(a).id) for a in actuators]
        if qpos_adr != list(range(n)) or dof_adr != list(range(n)) or act_ids != list(range(n)):
            raise ValueError("the arm joints and actuators must be the model's first 7")
        kp = model.actuator_gainprm[:n, 0]
        kv = -model.actuator_biasprm[:n, 2]
        #: Velocity lead of the joint targets (s, (7,)): kv / kp of each position actuator.
        self.lead_s: FloatArray = kv / kp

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
        self._A = np.zeros((6, 6))
        self._A_diag = self._A.reshape(-1)[::7]  # view of the diagonal
        self._lambda2 = cfg.damping**2
        self._e = np.zeros(6)
        self._y = np.zeros(6)
        self._quat = np.zeros(4)
        self._quat_neg = np.zeros(4)
        self._quat_err = np.zeros(4)
        self._rot_err = np.zeros(3)
        self._tmp = np.zeros(n)
        self.quat_ref: FloatArray = np.array([1.0, 0.0, 0.0, 0.0])
        self.q_ref: FloatArray = np.zeros(n)
        self.q_rest: FloatArray = np.zeros(n)
        #: Joint velocity command of the last step after all limits (rad/s, (7,)).
        self.qdot: FloatArray = np.zeros(n)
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
        self.v_commanded[:] = 0.0
        self.last_scale = 1.0
        data.ctrl[:7] = self.q_ref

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
        mujoco.mju_mat2Quat(self._quat, data.site_xmat[sid])
        mujoco.mju_negQuat(self._quat_neg, self._quat)
        mujoco.mju_mulQuat(self._quat_err, self.quat_ref, self._quat_neg)
        mujoco.mju_quat2Vel(self._rot_err, self._quat_err, 1.0)
        e = self._e
        e[:3] = v_ee_base
        np.multiply(self._rot_err, cfg.rotation_gain_per_s, out=e[3:])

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
        speed = float(np.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]))
        k_null = cfg.nullspace_gain_per_s * min(1.0, speed / cfg.nominal_speed_m_s)
        if k_null > 0.0:
            qn = self.q_rest - self.q_ref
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

        # Integrate the targets. No limit clamp needed: within the ramp a step covers at
        # most dt * cap / zone (< 2 % at 2 ms) of the room left, so q_ref never passes
        # lo/hi. Anti-windup: keep the targets within windup_rad of the measured joints
        # (when the arm is blocked, e.g. pressed on the table, they must not run away).
        tmp = self._tmp
        np.multiply(qdot, dt, out=tmp)
        q += tmp
        qm = data.qpos[:7]
        np.subtract(qm, cfg.windup_rad, out=tmp)
        np.maximum(q, tmp, out=q)
        np.add(qm, cfg.windup_rad, out=tmp)
        np.minimum(q, tmp, out=q)
        np.multiply(self.lead_s, qdot, out=tmp)
        np.add(q, tmp, out=data.ctrl[:7])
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
