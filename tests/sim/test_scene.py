"""The compiled scene: gripper mounting, TCP, options, objects; and the model-loading error."""

from __future__ import annotations

import time
from pathlib import Path

import mujoco
import numpy as np
import pytest

from sim import scene, tasks
from sim.errors import ModelUnavailableError
from sim.twin import Twin

from ._helpers import angle_deg


@pytest.mark.parametrize("task", tasks.TASK_NAMES)
def test_model_builds(task: str) -> None:
    m = scene.build_model(task)
    assert m.site(scene.TCP_SITE).id >= 0
    assert m.nu == 8  # 7 arm position actuators + the gripper
    assert m.nkey == 0  # the arm's keyframes were deleted before attaching
    assert m.opt.timestep == pytest.approx(0.002)
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert m.opt.impratio == pytest.approx(10.0)
    # gravity compensation on every robot body
    robot = [b for b in range(m.nbody) if b not in (0, m.body(scene.OBJECT_BODY).id)]
    robot = [b for b in robot if m.body(b).name != scene.TEE_BODY]
    assert np.all(m.body_gravcomp[robot] == 1.0)
    # the base/shoulder contact is excluded
    base, shoulder = m.body("base_link").id, m.body("shoulder_link").id
    signatures = set(m.exclude_signature.tolist())
    assert (base << 16) + shoulder in signatures or (shoulder << 16) + base in signatures
    # the object has the task's mass
    assert m.body_subtreemass[m.body(scene.OBJECT_BODY).id] == pytest.approx(
        tasks.get_task(task).object.mass_kg
    )


def test_gripper_mounted_as_menagerie_says(twin: Twin) -> None:
    m, d = twin.model, twin.data
    assert "gripper/base_mount" not in [m.body(i).name for i in range(m.nbody)]
    base = m.body(scene.GRIPPER_PREFIX + "base")
    assert m.body(int(m.body_parentid[base.id])).name == "bracelet_link"
    np.testing.assert_allclose(m.body_pos[base.id], [0, 0, -0.06149039], atol=1e-9)
    quat = np.array([0.0, -1.0, 1.0, 0.0]) / np.sqrt(2.0)
    np.testing.assert_allclose(m.body_quat[base.id], quat, atol=1e-12)
    # TCP: 0.181525 m from the bracelet_link origin along its z axis (outwards = -z).
    bracelet = m.body("bracelet_link").id
    sid = m.site(scene.TCP_SITE).id
    rel = d.xmat[bracelet].reshape(3, 3).T @ (d.site_xpos[sid] - d.xpos[bracelet])
    np.testing.assert_allclose(rel, [0, 0, -0.181525], atol=1e-9)


def test_tcp_frame_convention(twin: Twin) -> None:
    """x = approach (towards the fingertips), y = closing axis; at the start = base frame."""
    m, d = twin.model, twin.data
    R = twin.tcp_rotation()
    p = twin.tcp_position()
    assert angle_deg(twin.tcp_quaternion(), tasks.START_TCP_QUATERNION) < 0.01
    np.testing.assert_allclose(p, tasks.START_TCP_POSITION, atol=1e-6)
    base = d.xpos[m.body(scene.GRIPPER_PREFIX + "base").id]
    # the TCP lies 0.181525 - 0.06149039 = 0.12 m ahead of the gripper base, on its axis
    np.testing.assert_allclose((p - base) @ R, [0.181525 - 0.06149039, 0, 0], atol=1e-9)
    left = d.geom_xpos[m.geom(scene.LEFT_PAD_GEOMS[0]).id] - p
    right = d.geom_xpos[m.geom(scene.RIGHT_PAD_GEOMS[0]).id] - p
    assert (left @ R)[1] > 0.04 and (right @ R)[1] < -0.04  # pads on +y / -y
    assert abs((left @ R)[2]) < 1e-3 and abs((right @ R)[2]) < 1e-3
    assert twin.gripper_opening() == pytest.approx(0.085, abs=0.002)


def test_start_pose_is_clear_of_limits(twin: Twin) -> None:
    c = twin.controller
    q = tasks.START_JOINT_POSITIONS
    room = np.minimum(q - c.joint_range[:, 0], c.joint_range[:, 1] - q)
    assert np.all(room > c.config.limit_margin_rad + c.config.limit_zone_rad)
    np.testing.assert_allclose(twin.joint_positions(), q)


@pytest.mark.parametrize(
    ("task", "goal"), [(t, g) for t in tasks.TASK_NAMES for g in tasks.goal_names(t)]
)
def test_objects_rest_where_placed(twin: Twin, task: str, goal: str) -> None:
    twin.reset(task, goal)
    x, y = tasks.object_xy(task, goal)
    p0 = twin.object_position()
    np.testing.assert_allclose(p0[:2], [x, y])
    for _ in range(50):
        twin.step(np.zeros(3), 0.01)
    assert np.linalg.norm(twin.object_position() - p0) < 1e-3
    assert angle_deg(twin.object_quaternion(), np.array([1.0, 0, 0, 0])) < 0.5
    assert np.linalg.norm(twin.tcp_position() - tasks.START_TCP_POSITION) < 1e-4


def test_reset_is_fast(twin: Twin) -> None:
    for task in tasks.TASK_NAMES:
        for goal in tasks.goal_names(task):
            t0 = time.perf_counter()
            twin.reset(task, goal)
            assert time.perf_counter() - t0 < 0.2
            assert twin.time == 0.0
            assert twin.task == task and twin.goal == goal


def test_missing_models_raise_a_clear_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MENAGERIE_ROOT", str(tmp_path))
    scene.clear_cache()  # (the cache is keyed by MENAGERIE_ROOT anyway)
    with pytest.raises(ModelUnavailableError, match="MENAGERIE_ROOT") as exc:
        scene.build_model("pringles")
    message = str(exc.value)
    assert str(tmp_path) in message
    assert "kinova_gen3" in message and "robotiq_2f85" in message
    assert "download" in message
    with pytest.raises(ModelUnavailableError, match="MENAGERIE_ROOT"):
        Twin()
