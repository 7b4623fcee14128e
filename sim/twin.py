"""The MuJoCo twin of the study's Kinova Gen3 + Robotiq 2F-85: physics, TCP velocity
control and the grasp action, behind the small API the control loop uses.

Frames and units: everything is in the robot's base frame (= MuJoCo world frame; x
forward, y left, z up, table top at z = 0), metres, seconds, radians. The TCP
frame is the site ``tcp``: x = approach axis (out through the fingers), y = finger
closing axis, z = x cross y; its orientation is held at ``tasks.START_TCP_QUATERNION``
(aligned with the base frame) through a trial.

Time advances only in :meth:`Twin.step` (or the pair :meth:`Twin.ik_step` +
:meth:`Twin.physics_step`), one MuJoCo timestep at a time, so runs are deterministic
and as fast as the machine allows. The kinematics in ``data`` are always fresh for
the current ``qpos``: a physics step is ``mj_step2`` (finish the step with the new
ctrl) followed by ``mj_step1`` (positions and velocities of the next state).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import mujoco
import numpy as np
import numpy.typing as npt

from sim import scene, tasks
from sim.cartesian import CartesianVelocityController, ControllerConfig
from sim.grasp_phase import GraspPhase
from sim.scene_poses import ScenePoses

_log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

#: Gripper actuator commands (the 2F-85 model's ctrl range is 0 .. 255).
GRIPPER_OPEN_CTRL = 0.0
GRIPPER_CLOSED_CTRL = 255.0
#: Finger pad collision boxes: half thickness (m), to turn pad centres into faces.
_PAD_HALF_THICKNESS_M = 0.004
_PAD_FACES_M = 2.0 * _PAD_HALF_THICKNESS_M
_OBJ_SITE = mujoco.mjtObj.mjOBJ_SITE


@dataclass(frozen=True)
class GraspConfig:
    """Timing, speeds and the success test of the grasp action.

    Approach: servo the TCP ``tasks.APPROACH_DISTANCE_M`` along its approach axis at
    up to ``approach_speed_m_s`` (P gain ``position_gain_per_s``); it ends when
    within ``arrive_tolerance_m`` or after ``approach_timeout_s`` (blocked fingers).
    Close: gripper ctrl to closed; ends when the fingers have stopped (driver joint
    speed below ``finger_still_rad_s`` after at least ``close_min_s``) or after
    ``close_timeout_s``. Lift: servo ``tasks.LIFT_HEIGHT_M`` up at up to
    ``lift_speed_m_s``, then hold ``hold_s``. Success: each finger pad presses on the
    object with a total normal force of at least ``min_pad_force_n`` and the object
    rose by at least ``min_object_rise_fraction`` of the TCP's rise. The paper's
    criterion, the object inside the gripper after its first closing, is judged
    when the close ends: each pad presses on the object with at least
    ``min_pad_force_n``.
    """

    approach_speed_m_s: float = 0.06
    lift_speed_m_s: float = 0.05
    position_gain_per_s: float = 4.0
    arrive_tolerance_m: float = 0.0015
    approach_timeout_s: float = 2.0
    close_min_s: float = 0.4
    close_timeout_s: float = 1.5
    finger_still_rad_s: float = 0.02
    lift_timeout_s: float = 2.5
    hold_s: float = 0.3
    min_pad_force_n: float = 1.0
    min_object_rise_fraction: float = 0.7


@dataclass
class _Scene:
    """One task's compiled model with its data, controller and element ids."""

    model: mujoco.MjModel
    data: mujoco.MjData
    controller: CartesianVelocityController
    site_id: int
    object_body: int
    object_qpos: int
    object_geoms: frozenset[int]
    left_pads: frozenset[int]
    right_pads: frozenset[int]
    left_pad1: int
    right_pad1: int
    gripper_act: int
    finger_dof: int
    tee_mocap: int  # -1 when the task has no tee
    # Views into ``data`` made once (its buffers live as long as it does): indexing MjData
    # anew costs a view per read, several per control tick.
    tcp_xpos: FloatArray
    tcp_xmat: FloatArray
    tcp_yaxis: FloatArray  # column 1 of tcp_xmat: the TCP's y (closing) axis
    arm_qpos: FloatArray
    arm_qvel: FloatArray
    left_pad_xpos: FloatArray
    right_pad_xpos: FloatArray
    object_xpos: FloatArray
    object_xquat: FloatArray
    tcp_vel6: FloatArray  # work buffer of mj_objectVelocity: (angular, linear)
    tcp_vel_lin: FloatArray  # view of its linear part


def _make_scene(model: mujoco.MjModel, controller_config: ControllerConfig) -> _Scene:
    data = mujoco.MjData(model)
    controller = CartesianVelocityController(
        model,
        site=scene.TCP_SITE,
        joints=scene.ARM_JOINTS,
        actuators=scene.ARM_JOINTS,
        config=controller_config,
    )
    obj = int(model.body(scene.OBJECT_BODY).id)
    geoms = frozenset(int(g) for g in np.flatnonzero(model.geom_bodyid == obj))
    tee_mocap = -1
    if any(model.body(i).name == scene.TEE_BODY for i in range(model.nbody)):
        tee_mocap = int(model.body_mocapid[model.body(scene.TEE_BODY).id])
    finger_joint = model.joint(scene.GRIPPER_PREFIX + "right_driver_joint").id
    site_id = int(model.site(scene.TCP_SITE).id)
    left_pad1 = int(model.geom(scene.LEFT_PAD_GEOMS[0]).id)
    right_pad1 = int(model.geom(scene.RIGHT_PAD_GEOMS[0]).id)
    vel6 = np.zeros(6)
    return _Scene(
        model=model,
        data=data,
        controller=controller,
        site_id=site_id,
        object_body=obj,
        object_qpos=int(model.jnt_qposadr[model.joint(scene.OBJECT_JOINT).id]),
        object_geoms=geoms,
        left_pads=frozenset(int(model.geom(g).id) for g in scene.LEFT_PAD_GEOMS),
        right_pads=frozenset(int(model.geom(g).id) for g in scene.RIGHT_PAD_GEOMS),
        left_pad1=left_pad1,
        right_pad1=right_pad1,
        gripper_act=int(model.actuator(scene.GRIPPER_ACTUATOR).id),
        finger_dof=int(model.jnt_dofadr[finger_joint]),
        tee_mocap=tee_mocap,
        tcp_xpos=data.site_xpos[site_id],
        tcp_xmat=data.site_xmat[site_id],
        tcp_yaxis=data.site_xmat[site_id][1::3],
        arm_qpos=data.qpos[:7],
        arm_qvel=data.qvel[:7],
        left_pad_xpos=data.geom_xpos[left_pad1],
        right_pad_xpos=data.geom_xpos[right_pad1],
        object_xpos=data.xpos[obj],
        object_xquat=data.xquat[obj],
        tcp_vel6=vel6,
        tcp_vel_lin=vel6[3:],
    )


class Twin:
    """The simulated arm, gripper and task object.

    Construction compiles (and caches, process-wide) one model per task, which takes
    about a second the first time; :meth:`reset` then switches task and goal in well
    under a millisecond. The twin starts reset to the first task's first goal.

    ``model`` and ``data`` are the current task's MuJoCo model and data (for the 3D
    view); both are replaced when :meth:`reset` switches to another task. Do not
    write to them. State accessors return copies.
    """

    def __init__(
        self,
        *,
        timestep: float = 0.002,
        controller_config: ControllerConfig | None = None,
        grasp_config: GraspConfig | None = None,
    ) -> None:
        if not timestep > 0.0:
            raise ValueError(f"timestep must be positive, got {timestep!r}")
        self.timestep = float(timestep)
        cc = controller_config or ControllerConfig()
        if cc.workspace_lo_m is None and cc.workspace_hi_m is None:
            # The Cartesian hold keeps its reference inside the study's safety box.
            lo, hi = tasks.WORKSPACE_MIN.tolist(), tasks.WORKSPACE_MAX.tolist()
            cc = dataclasses.replace(
                cc, workspace_lo_m=(lo[0], lo[1], lo[2]), workspace_hi_m=(hi[0], hi[1], hi[2])
            )
        self.controller_config = cc
        self.grasp_config = grasp_config or GraspConfig()
        self._scenes: dict[str, _Scene] = {
            t: _make_scene(scene.build_model(t, timestep=self.timestep), self.controller_config)
            for t in tasks.TASK_NAMES
        }
        self._s = self._scenes[tasks.TASK_NAMES[0]]
        self._v = np.zeros(3)
        self._substeps: dict[float, int] = {}
        self._zero3 = np.zeros(3)
        self._grasp_v = np.zeros(3)
        self._grasp_target = np.zeros(3)
        self._grasp_phase = GraspPhase.IDLE
        self._grasp_succeeded: bool | None = None
        self._grasp_first_close: bool | None = None
        self._phase_start_time = 0.0
        self._hold_start_time: float | None = None
        self._object_z_at_close = 0.0
        self._tcp_z_at_close = 0.0
        self.task = ""
        self.goal = ""
        self.reset(tasks.TASK_NAMES[0], tasks.goal_names(tasks.TASK_NAMES[0])[0])

    # -- the MuJoCo objects ------------------------------------------------------------

    @property
    def model(self) -> mujoco.MjModel:
        """The current task's compiled model (read-only by convention)."""
        return self._s.model

    @property
    def data(self) -> mujoco.MjData:
        """The current task's simulation data (read-only by convention)."""
        return self._s.data

    @property
    def controller(self) -> CartesianVelocityController:
        """The current task's TCP velocity controller."""
        return self._s.controller

    # -- reset -------------------------------------------------------------------------

    def reset(self, task: str, goal: str) -> None:
        """Set up ``task`` with its object placed for ``goal``, the arm at the start pose
        (``tasks.START_JOINT_POSITIONS``), the gripper open, the grasp IDLE, time 0.

        Raises :class:`sim.errors.UnknownTaskError` for an unknown task or goal.
        """
        x, y = tasks.object_xy(task, goal)  # validates task and goal
        t = tasks.get_task(task)
        s = self._scenes[task]
        m, d = s.model, s.data
        mujoco.mj_resetData(m, d)
        d.qpos[:7] = tasks.START_JOINT_POSITIONS
        a = s.object_qpos
        d.qpos[a : a + 3] = (x, y, t.object.centre_height_m)
        d.qpos[a + 3 : a + 7] = (1.0, 0.0, 0.0, 0.0)
        if s.tee_mocap >= 0:
            d.mocap_pos[s.tee_mocap] = (x, y, 0.0)
        d.ctrl[s.gripper_act] = GRIPPER_OPEN_CTRL
        mujoco.mj_forward(m, d)
        s.controller.reset(d, q_rest=tasks.START_JOINT_POSITIONS)
        s.controller.quat_ref[:] = tasks.START_TCP_QUATERNION
        self._s = s
        self.task, self.goal = task, goal
        self._grasp_phase = GraspPhase.IDLE
        self._grasp_succeeded = None
        self._grasp_first_close = None
        self._hold_start_time = None
        _log.debug("twin reset: task=%s goal=%s object at (%.3f, %.3f)", task, goal, x, y)

    # -- state -------------------------------------------------------------------------

    @property
    def time(self) -> float:
        """Simulated time since the last reset (s)."""
        return float(self._s.data.time)

    def tcp_position(self) -> FloatArray:
        """TCP position (m, base frame, (3,)); a copy."""
        return self._s.tcp_xpos.copy()

    def read_scene(self) -> ScenePoses:
        """Every body's pose now, with the task (what the 3D view draws); copies.

        Taken while another thread steps the twin, the poses can be up to one
        timestep apart.
        """
        s = self._s
        return ScenePoses(self.task, s.data.xpos.copy(), s.data.xquat.copy(), s.tcp_xpos.copy())

    def tcp_quaternion(self) -> FloatArray:
        """TCP orientation (w, x, y, z; base frame, (4,)); a new array."""
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, self._s.tcp_xmat)
        return quat

    def read_all(
        self,
    ) -> tuple[float, FloatArray, FloatArray, FloatArray, FloatArray, float, FloatArray]:
        """Everything a control tick reads, in one call (copies).

        ``(time s, tcp_position (3,), tcp_quaternion (4,), q (7,), dq (7,),
        gripper_opening m, tcp_velocity (3,) m/s)``: the same values as the single
        accessors, at a third of their combined cost.
        """
        t, p, quat, q, dq, v, opening = self.read_tick()[:7]
        return t, p, quat, q, dq, opening, v

    def read_tick(
        self,
    ) -> tuple[
        float,
        FloatArray,
        FloatArray,
        FloatArray,
        FloatArray,
        FloatArray,
        float,
        GraspPhase,
        bool | None,
        bool | None,
        FloatArray,
        FloatArray,
    ]:
        """What a robot reading holds, in one call (copies), in ``RobotState``'s order.

        ``(time s, tcp_position (3,), tcp_quaternion (4,), q (7,), dq (7,),
        tcp_velocity (3,) m/s, gripper_opening m, grasp_phase, grasp_succeeded,
        grasp_first_close, object_position (3,), object_quaternion (4,))``: the values
        of the single accessors, without a Python call for each.
        """
        s = self._s
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, s.tcp_xmat)
        mujoco.mj_objectVelocity(s.model, s.data, _OBJ_SITE, s.site_id, s.tcp_vel6, 0)
        # gripper_opening(), inlined
        lx, ly, lz = s.left_pad_xpos.tolist()
        rx, ry, rz = s.right_pad_xpos.tolist()
        y0, y1, y2 = s.tcp_yaxis.tolist()
        gap_along_y = (lx - rx) * y0 + (ly - ry) * y1 + (lz - rz) * y2
        return (
            float(s.data.time),
            s.tcp_xpos.copy(),
            quat,
            s.arm_qpos.copy(),
            s.arm_qvel.copy(),
            s.tcp_vel_lin.copy(),
            abs(gap_along_y) - _PAD_FACES_M,
            self._grasp_phase,
            self._grasp_succeeded,
            self._grasp_first_close,
            s.object_xpos.copy(),
            s.object_xquat.copy(),
        )

    def tcp_velocity(self) -> FloatArray:
        """Measured TCP linear velocity (m/s, base frame, (3,)); a new array.

        The velocity of the ``tcp`` site from the simulated joint speeds (what a
        Gen3 reports as its measured tool twist), at the current state.
        """
        s = self._s
        mujoco.mj_objectVelocity(s.model, s.data, _OBJ_SITE, s.site_id, s.tcp_vel6, 0)
        return s.tcp_vel_lin.copy()

    def tcp_rotation(self) -> FloatArray:
        """TCP orientation as a rotation matrix (base frame, (3, 3), columns = TCP axes); a copy."""
        return self._s.tcp_xmat.reshape(3, 3).copy()

    def joint_positions(self) -> FloatArray:
        """Arm joint angles q (rad, (7,)); a copy."""
        return self._s.arm_qpos.copy()

    def joint_velocities(self) -> FloatArray:
        """Arm joint speeds dq (rad/s, (7,)); a copy."""
        return self._s.arm_qvel.copy()

    def joint_targets(self) -> FloatArray:
        """Held arm joint targets q_ref (rad, (7,); see ``sim.cartesian``); a copy."""
        return self._s.controller.q_ref.copy()

    def gripper_opening(self) -> float:
        """Distance between the finger pads' inner faces along the closing axis (m; ~0.085 open)."""
        s = self._s
        lx, ly, lz = s.left_pad_xpos.tolist()
        rx, ry, rz = s.right_pad_xpos.tolist()
        y0, y1, y2 = s.tcp_yaxis.tolist()  # column 1 of the row-major xmat
        gap_along_y = (lx - rx) * y0 + (ly - ry) * y1 + (lz - rz) * y2
        return abs(gap_along_y) - _PAD_FACES_M

    def object_position(self) -> FloatArray:
        """Centre of the task's graspable object (m, base frame, (3,)); a copy."""
        return self._s.object_xpos.copy()

    def object_quaternion(self) -> FloatArray:
        """Orientation of the task's object (w, x, y, z; base frame, (4,)); a copy."""
        return self._s.object_xquat.copy()

    @property
    def grasp_phase(self) -> GraspPhase:
        """Where the grasp action stands."""
        return self._grasp_phase

    @property
    def grasp_succeeded(self) -> bool | None:
        """The grasp verdict: None until the grasp action has finished."""
        return self._grasp_succeeded

    @property
    def grasp_first_close(self) -> bool | None:
        """The paper's verdict: the object was inside the gripper (both pads pressing on it)
        when its first closing ended; None until the gripper has closed since the reset."""
        return self._grasp_first_close

    def pad_forces(self) -> tuple[float, float]:
        """Total normal force (N) of the (left, right) finger pads on the object, now.

        Recomputes the constraint forces for the current state (``mj_forward``, about
        50 us; the state and the trajectory are not changed).
        """
        s = self._s
        m, d = s.model, s.data
        mujoco.mj_forward(m, d)  # after mj_step1 the efc forces belong to the old contacts
        left = right = 0.0
        force = np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            if g1 in s.object_geoms:
                other = g2
            elif g2 in s.object_geoms:
                other = g1
            else:
                continue
            if other in s.left_pads:
                mujoco.mj_contactForce(m, d, i, force)
                left += force[0]
            elif other in s.right_pads:
                mujoco.mj_contactForce(m, d, i, force)
                right += force[0]
        return left, right

    # -- control -----------------------------------------------------------------------

    def step(self, v_ee_base: npt.ArrayLike, dt: float) -> FloatArray:
        """Command TCP linear velocity ``v_ee_base`` (m/s, base frame, (3,)) for ``dt`` s.

        ``dt`` must be a whole number (>= 1) of timesteps. Advances physics by ``dt``.
        Returns the TCP velocity actually commanded after the joint-speed caps and
        joint-limit avoidance: ``v_ee_base`` scaled by the uniform factor they imposed
        (m/s, base frame, (3,), of the last timestep; exactly zero for a zero command).
        While a grasp action runs the command is ignored and the grasp advances
        instead; the result is then what the grasp commanded at the last timestep
        (m/s, base frame), so the record shows the grasp's motion too.
        """
        n = self._substeps.get(dt) or self._count_substeps(dt)
        s = self._s
        m, d, controller, timestep = s.model, s.data, s.controller, self.timestep
        step1, step2 = mujoco.mj_step1, mujoco.mj_step2
        if self._grasp_phase.running:
            sent = self._zero3
            for _ in range(n):  # == _grasp_update(); ik_step(v); physics_step(), inlined
                self._grasp_update()
                v = self._grasp_v if self._grasp_phase.running else self._zero3
                sent = controller.step_contiguous(m, d, v, timestep)
                step2(m, d)
                step1(m, d)
            return sent.copy()
        v = self._v
        v[:] = v_ee_base
        x, y, z = v.tolist()
        if not math.isfinite(x + y + z):
            raise ValueError(f"v_ee_base must be finite, got {v_ee_base!r}")
        for _ in range(n):  # == ik_step(v); physics_step(), inlined
            controller.step_contiguous(m, d, v, timestep)
            step2(m, d)
            step1(m, d)
        return controller.v_commanded.copy()

    def _count_substeps(self, dt: float) -> int:
        """Timesteps in a control period of ``dt`` s; raises ValueError if not whole."""
        n = round(dt / self.timestep)
        if n < 1 or abs(n * self.timestep - dt) > 1e-9 * max(1.0, dt):
            raise ValueError(
                f"dt={dt!r} s must be a positive multiple of the timestep {self.timestep} s"
            )
        if len(self._substeps) > 64:
            self._substeps.clear()
        self._substeps[dt] = n
        return n

    def ik_step(self, v_ee_base: FloatArray) -> FloatArray:
        """Controller half of a timestep: compute qdot for TCP velocity ``v_ee_base``
        (m/s, base frame, (3,)) and integrate the arm's joint targets (ctrl) over one
        timestep. Returns the commanded TCP velocity (m/s, (3,); an internal buffer).
        """
        s = self._s
        return s.controller.step(s.model, s.data, v_ee_base, self.timestep)

    def physics_step(self) -> None:
        """Physics half of a timestep: ``mj_step2`` then ``mj_step1`` (fresh kinematics)."""
        s = self._s
        mujoco.mj_step2(s.model, s.data)
        mujoco.mj_step1(s.model, s.data)

    # -- the grasp action --------------------------------------------------------------

    def start_grasp(self) -> bool:
        """Start the grasp action (approach 5 cm along +x, close, lift 5 cm).

        Returns False (and does nothing) when a grasp is running or has finished
        since the last reset.
        """
        if self._grasp_phase is not GraspPhase.IDLE:
            return False
        approach_axis = self._s.tcp_xmat[0::3]  # TCP x in base frame
        self._grasp_target[:] = self.tcp_position() + tasks.APPROACH_DISTANCE_M * approach_axis
        self._enter(GraspPhase.APPROACH)
        return True

    def abort_grasp(self) -> bool:
        """Abort a running grasp action (the emergency stop): it ends FAILED, not held.

        The gripper keeps its current command; the arm stops at the next zero-velocity
        step. Returns False when no grasp action was running.
        """
        if not self._grasp_phase.running:
            return False
        _log.warning("grasp aborted in phase %s at t=%.3f s", self._grasp_phase.name, self.time)
        self._grasp_succeeded = False
        self._enter(GraspPhase.FAILED)
        return True

    def _enter(self, phase: GraspPhase) -> None:
        _log.debug("grasp: %s -> %s at t=%.3f s", self._grasp_phase.name, phase.name, self.time)
        self._grasp_phase = phase
        self._phase_start_time = self.time
        self._hold_start_time = None

    def _servo(self, max_speed: float) -> float:
        """Set the grasp velocity towards ``_grasp_target``; returns the distance left (m)."""
        err = self._grasp_target - self._s.tcp_xpos
        dist = math.sqrt(err @ err)
        gain = self.grasp_config.position_gain_per_s
        # err * gain, scaled to max_speed: on floats, the same products as numpy's
        ex, ey, ez = err.tolist()
        vx, vy, vz = ex * gain, ey * gain, ez * gain
        speed = dist * gain
        if speed > max_speed:
            f = max_speed / speed
            vx, vy, vz = vx * f, vy * f, vz * f
        v = self._grasp_v
        v[0], v[1], v[2] = vx, vy, vz
        return dist

    def _grasp_update(self) -> None:
        """Advance the grasp state machine by one timestep (sets ``_grasp_v``)."""
        cfg = self.grasp_config
        s = self._s
        d = s.data
        now = float(d.time)  # no time passes in here
        elapsed = now - self._phase_start_time
        phase = self._grasp_phase
        if phase is GraspPhase.APPROACH:
            dist = self._servo(cfg.approach_speed_m_s)
            if dist < cfg.arrive_tolerance_m or elapsed >= cfg.approach_timeout_s:
                d.ctrl[s.gripper_act] = GRIPPER_CLOSED_CTRL
                self._enter(GraspPhase.CLOSE)
        elif phase is GraspPhase.CLOSE:
            self._servo(cfg.approach_speed_m_s)  # hold the TCP where the approach ended
            still = abs(d.qvel[s.finger_dof]) < cfg.finger_still_rad_s
            if (elapsed >= cfg.close_min_s and still) or elapsed >= cfg.close_timeout_s:
                self._object_z_at_close = float(d.xpos[s.object_body][2])
                self._tcp_z_at_close = float(s.tcp_xpos[2])
                self._grasp_first_close = bool(min(self.pad_forces()) >= cfg.min_pad_force_n)
                self._grasp_target[2] += tasks.LIFT_HEIGHT_M
                self._enter(GraspPhase.LIFT)
        elif phase is GraspPhase.LIFT:
            dist = self._servo(cfg.lift_speed_m_s)
            if self._hold_start_time is None and (
                dist < cfg.arrive_tolerance_m or elapsed >= cfg.lift_timeout_s
            ):
                self._hold_start_time = now
            if self._hold_start_time is not None and now - self._hold_start_time >= cfg.hold_s:
                self._finish()

    def _finish(self) -> None:
        cfg = self.grasp_config
        s = self._s
        left, right = self.pad_forces()
        tcp_rise = float(s.tcp_xpos[2]) - self._tcp_z_at_close
        obj_rise = float(s.data.xpos[s.object_body][2]) - self._object_z_at_close
        held = min(left, right) >= cfg.min_pad_force_n
        rose = tcp_rise > 0.0 and obj_rise >= cfg.min_object_rise_fraction * tcp_rise
        self._grasp_succeeded = bool(held and rose)
        _log.info(
            "grasp %s: pad forces %.2f / %.2f N, object rose %.1f mm with the TCP's %.1f mm",
            "succeeded" if self._grasp_succeeded else "failed",
            left,
            right,
            obj_rise * 1e3,
            tcp_rise * 1e3,
        )
        self._grasp_v[:] = 0.0
        self._enter(GraspPhase.SUCCEEDED if self._grasp_succeeded else GraspPhase.FAILED)

    # -- a mirror of another arm, and a gripper driven from outside ----------------------

    def show_joints(self, q: npt.ArrayLike) -> None:
        """Put the arm at joint angles ``q`` (rad, (7,)) without physics or time passing.

        For a kinematic mirror of a real arm (the 3D view of a Gen3): the bodies' poses
        follow the measured joints; contacts, the object and the controller are not
        touched. Do not mix with :meth:`step` on the same twin.
        """
        s = self._s
        s.arm_qpos[:] = q
        mujoco.mj_kinematics(s.model, s.data)

    def command_gripper(self, closed_fraction: float) -> None:
        """Set the gripper's position command: 0 open ... 1 closed (what a Kortex
        ``GripperCommand`` in position mode asks for). Takes effect at the next steps."""
        if not 0.0 <= closed_fraction <= 1.0:
            raise ValueError(f"closed_fraction must be in [0, 1], got {closed_fraction!r}")
        s = self._s
        s.data.ctrl[s.gripper_act] = GRIPPER_OPEN_CTRL + closed_fraction * (
            GRIPPER_CLOSED_CTRL - GRIPPER_OPEN_CTRL
        )
