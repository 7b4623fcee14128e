"""The twin's scene posed as a recorded sample shows it: kinematics only, no physics.

:class:`RecordedPose` owns a MuJoCo model and data of the trial's task. For a
sample it sets ``qpos`` (the arm's seven joints as recorded, the gripper's
linkage from the recorded opening, the object where it stood) and runs
``mj_forward``: nothing is simulated, so the arm is exactly where the recording
says it was, and its TCP comes out where the recorded TCP was.

The gripper: samples record the opening between the finger pads (m), not the
linkage's joints. :func:`gripper_table` closes the twin's gripper once, in free
air, and keeps each joint's angle against the opening; a sample's linkage is
interpolated from that table. The object: at its recorded pose (samples record
it since migration 0007, on the twin); in samples without it (recorded before,
or on the real arm, which does not know it) it is drawn where the trial placed
it, and :attr:`RecordedPose.object_note` says so.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import mujoco
import numpy as np
import numpy.typing as npt

from backend.replay.recording import TrialRecording
from sim import scene, tasks

FloatArray = npt.NDArray[np.float64]

#: Control ticks the gripper table closes over (2 ms each): slow enough to stay quasi-static.
_CLOSE_STEPS = 900
#: Ticks held open first, and closed at the end (the fingers settle).
_SETTLE_STEPS = 150

#: Half thickness of a finger pad's collision box (m), as the twin measures the opening.
PAD_HALF_THICKNESS_M = 0.004

OBJECT_RECORDED = "The object at its recorded pose."
OBJECT_NOT_RECORDED = (
    "**The object's pose is not in these samples** (recorded before it was, or on the "
    "real arm): it is drawn where the trial placed it, also when the robot lifted it."
)
OBJECT_PARTLY_RECORDED = (
    "The object at its recorded pose; where a sample lacks it, where the trial placed it."
)


@dataclass(frozen=True)
class GripperTable:
    """The gripper's joint angles against its opening: ``opening`` (k,) m, increasing;
    ``qpos`` (k, n) rad, one column per joint in ``joints`` (names)."""

    joints: tuple[str, ...]
    opening: FloatArray
    qpos: FloatArray

    def angles(self, opening: float) -> FloatArray:
        """The joints' angles (n,) at ``opening`` (clamped to the table; NaN: fully open)."""
        o = float(opening)
        if not math.isfinite(o):
            return self.qpos[-1].copy()
        return np.array(
            [np.interp(o, self.opening, self.qpos[:, j]) for j in range(self.qpos.shape[1])]
        )


def _gripper_joints(model: mujoco.MjModel) -> list[int]:
    return [
        j
        for j in range(model.njnt)
        if model.joint(j).name.startswith(scene.GRIPPER_PREFIX)
        and int(model.jnt_type[j]) in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE)
    ]


@functools.cache
def gripper_table() -> GripperTable:
    """Close the twin's gripper once in free air (the arm held at its start pose).

    The same 2F-85 is in every task's scene; this runs once per process (about
    a second of simulated time, a fraction of a second of computing).
    """
    from sim.twin import Twin  # noqa: PLC0415 - the full twin is needed only here

    twin = Twin()
    task = tasks.TASK_NAMES[0]
    twin.reset(task, tasks.goal_names(task)[0])
    model, data = twin.model, twin.data
    joints = _gripper_joints(model)
    adr = [int(model.jnt_qposadr[j]) for j in joints]
    zero = np.zeros(3)
    openings: list[float] = []
    rows: list[list[float]] = []
    total = _SETTLE_STEPS + _CLOSE_STEPS + _SETTLE_STEPS
    for k in range(total):
        closed = min(1.0, max(0.0, (k - _SETTLE_STEPS) / _CLOSE_STEPS))
        twin.command_gripper(closed)
        twin.step(zero, twin.timestep)
        openings.append(twin.gripper_opening())
        rows.append([float(data.qpos[a]) for a in adr])
    o = np.asarray(openings)
    q = np.asarray(rows)
    order = np.argsort(o, kind="stable")
    o, q = o[order], q[order]
    keep = np.concatenate([[True], np.diff(o) > 1e-7])  # np.interp wants increasing x
    return GripperTable(
        joints=tuple(model.joint(j).name for j in joints), opening=o[keep], qpos=q[keep]
    )


class RecordedPose:
    """The scene of ``recording``'s task, posed sample by sample (see the module doc)."""

    def __init__(self, recording: TrialRecording) -> None:
        self.recording = recording
        self.model: mujoco.MjModel = scene.build_model(recording.task)
        self.data = mujoco.MjData(self.model)
        m, d = self.model, self.data
        self._table = gripper_table()
        self._gripper_adr = np.array(
            [int(m.jnt_qposadr[m.joint(name).id]) for name in self._table.joints], dtype=np.intp
        )
        obj_adr = int(m.jnt_qposadr[m.joint(scene.OBJECT_JOINT).id])
        self._object_adr = obj_adr
        self._site = int(m.site(scene.TCP_SITE).id)
        self._pads = (
            int(m.geom(scene.LEFT_PAD_GEOMS[0]).id),
            int(m.geom(scene.RIGHT_PAD_GEOMS[0]).id),
        )
        x, y = tasks.object_xy(recording.task, recording.goal)  # validates task and goal
        t = tasks.get_task(recording.task)
        mujoco.mj_resetData(m, d)
        d.qpos[obj_adr : obj_adr + 3] = (x, y, t.object.centre_height_m)
        d.qpos[obj_adr + 3 : obj_adr + 7] = (1.0, 0.0, 0.0, 0.0)
        if t.tee:
            tee = int(m.body_mocapid[m.body(scene.TEE_BODY).id])
            d.mocap_pos[tee] = (x, y, 0.0)
        self._placement = d.qpos[obj_adr : obj_adr + 7].copy()
        recorded = recording.object_recorded
        self._object_recorded = recorded
        if recorded.all():
            self.object_note = OBJECT_RECORDED
        elif recorded.any():
            self.object_note = OBJECT_PARTLY_RECORDED
        else:
            self.object_note = OBJECT_NOT_RECORDED
        self.index = -1
        self.show(0)

    def show(self, index: int) -> None:
        """Pose the scene as sample ``index`` recorded it (``qpos`` set, then ``mj_forward``)."""
        rec = self.recording
        if not 0 <= index < len(rec):
            raise IndexError(f"sample {index} out of range: trial {rec.trial_id} has {len(rec)}")
        d = self.data
        d.qpos[:7] = rec.q[index]
        d.qpos[self._gripper_adr] = self._table.angles(float(rec.gripper_opening[index]))
        a = self._object_adr
        if self._object_recorded[index]:
            quat = rec.quat_object[index]
            d.qpos[a : a + 3] = rec.p_object[index]
            d.qpos[a + 3 : a + 7] = quat / np.linalg.norm(quat)
        else:
            d.qpos[a : a + 7] = self._placement
        d.qvel[:] = 0.0
        mujoco.mj_forward(self.model, d)
        self.index = int(index)

    def show_time(self, t: float) -> int:
        """Pose the scene at loop time ``t`` (the sample at or before it); its index."""
        i = self.recording.index_at(t)
        if i != self.index:
            self.show(i)
        return i

    @property
    def joints(self) -> FloatArray:
        """The arm's joint angles as posed (rad, (7,)); a copy."""
        return self.data.qpos[:7].copy()

    @property
    def tcp_position(self) -> FloatArray:
        """The TCP as posed (m, (3,)); a copy."""
        return self.data.site_xpos[self._site].copy()

    @property
    def gripper_opening(self) -> float:
        """The opening between the finger pads as posed (m), measured as the twin does."""
        d = self.data
        gap = d.geom_xpos[self._pads[0]] - d.geom_xpos[self._pads[1]]
        closing_axis = d.site_xmat[self._site].reshape(3, 3)[:, 1]
        return abs(float(gap @ closing_axis)) - 2.0 * PAD_HALF_THICKNESS_M

    @property
    def object_position(self) -> FloatArray:
        """Where the object is drawn (m, (3,)); a copy."""
        a = self._object_adr
        return self.data.qpos[a : a + 3].copy()
