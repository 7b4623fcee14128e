"""What the 3D view draws, through the Robot interface: the twin's bodies, the Gen3's mirror."""

from __future__ import annotations

import time

import mujoco
import numpy as np
import pytest

from backend.robots.base import RobotNotConnectedError
from backend.robots.gen3 import Gen3Config
from backend.robots.kortex_emulator import EmulatorConfig
from backend.robots.kortex_emulator.robot import EmulatedGen3
from backend.robots.twin import TwinRobot
from sim import scene as sim_scene

ARM_BODIES = ("shoulder_link", "forearm_link", "bracelet_link", "gripper/base")


def body(task: str, name: str) -> int:
    return int(mujoco.mj_name2id(sim_scene.build_model(task), mujoco.mjtObj.mjOBJ_BODY, name))


def test_the_twins_scene_is_its_bodies_now_as_copies() -> None:
    robot = TwinRobot()
    with pytest.raises(RobotNotConnectedError, match="read_scene"):
        robot.read_scene()
    robot.connect()
    try:
        robot.reset("golf_ball", "near")
        scene = robot.read_scene()
        data = robot.twin.data
        assert scene.task == "golf_ball"
        assert scene.xpos_base_m.shape == (sim_scene.build_model("golf_ball").nbody, 3)
        np.testing.assert_array_equal(scene.xpos_base_m, data.xpos)
        np.testing.assert_array_equal(scene.xquat_base, data.xquat)
        np.testing.assert_array_equal(scene.p_tcp_base_m, robot.twin.tcp_position())
        for _ in range(50):
            robot.command_velocity(np.array([0.0, 0.1, 0.0]), 0.002)
        assert not np.allclose(scene.xpos_base_m, data.xpos)  # a copy: it stayed
    finally:
        robot.disconnect()


def test_the_gen3s_scene_is_a_kinematic_mirror_at_the_arms_measured_joints() -> None:
    robot = EmulatedGen3(
        Gen3Config(command_timeout_s=0.3, feedback_timeout_s=0.5),
        emulator=EmulatorConfig(twist_latency_s=0.01),
    )
    robot.connect()
    try:
        robot.reset("cylinder", "far")
        before = robot.read_scene().p_tcp_base_m
        end = time.monotonic() + 1.0
        while time.monotonic() < end:  # move the arm, so that the mirror must follow it
            robot.read_state()
            robot.command_velocity(np.array([0.0, 0.08, 0.0]), 1 / 40)
            time.sleep(1 / 40)
        robot.stop()
        time.sleep(0.3)  # at rest, and the feedback (>= 100 Hz) has caught up
        arm = robot.arm.twin  # the emulated arm itself: what the mirror must show
        scene = robot.read_scene()
        assert scene.task == "cylinder"
        assert scene.xpos_base_m.shape == arm.data.xpos.shape
        for name in ARM_BODIES:
            i = body("cylinder", name)
            np.testing.assert_allclose(scene.xpos_base_m[i], arm.data.xpos[i], atol=2e-3)
        np.testing.assert_allclose(scene.p_tcp_base_m, arm.tcp_position(), atol=2e-3)
        assert np.linalg.norm(scene.p_tcp_base_m - before) > 0.03  # it followed the arm
    finally:
        robot.disconnect()
