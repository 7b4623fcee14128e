"""TCP velocity control: tracking, joint limits and caps, reachability, determinism."""

from __future__ import annotations

import itertools

import mujoco
import numpy as np
import pytest

from sim import tasks
from sim.twin import Twin

from ._helpers import angle_deg, drive_to

AXES = [(axis, sign) for axis in range(3) for sign in (1.0, -1.0)]


@pytest.mark.parametrize(("axis", "sign"), AXES, ids=[f"{'+-'[s < 0]}{'xyz'[a]}" for a, s in AXES])
def test_velocity_tracking(twin: Twin, axis: int, sign: float) -> None:
    """0.1 m/s for 1 s from the start pose moves the TCP 0.1 m +- 5 mm, drift < 1 deg."""
    v = np.zeros(3)
    v[axis] = 0.1 * sign
    p0 = twin.tcp_position()
    worst = 0.0
    for _ in range(500):
        out = twin.step(v, 0.002)
        worst = max(worst, angle_deg(twin.tcp_quaternion(), tasks.START_TCP_QUATERNION))
    assert twin.time == pytest.approx(1.0)
    moved = twin.tcp_position() - p0
    assert moved[axis] * sign == pytest.approx(0.1, abs=0.005)
    assert np.linalg.norm(np.delete(moved, axis)) < 0.002  # straight
    assert worst < 1.0
    np.testing.assert_allclose(out, v, atol=2e-3)  # nothing bound: commanded = asked


DIRECTIONS = [np.eye(3)[a] * s for a, s in AXES] + [
    np.array(c) / np.sqrt(3.0) for c in itertools.product((1.0, -1.0), repeat=3)
]


@pytest.mark.slow
@pytest.mark.parametrize("direction", DIRECTIONS, ids=lambda d: ",".join(f"{v:+.0f}" for v in d))
def test_joint_limits_and_speed_caps_hold_when_driven_hard(
    twin: Twin, direction: np.ndarray
) -> None:
    """0.5 m/s into a far corner for 3 s: joints stay inside their ranges with the margin."""
    c = twin.controller
    lo, hi = c.joint_range[:, 0], c.joint_range[:, 1]
    margin = c.config.limit_margin_rad
    caps = np.array(c.config.speed_caps_rad_s)
    v = 0.5 * direction
    for _ in range(300):
        out = twin.step(v, 0.01)
        q, q_ref = twin.joint_positions(), twin.joint_targets()
        assert np.all(np.isfinite(q))
        assert np.all(q_ref >= lo + margin - 1e-9) and np.all(q_ref <= hi - margin + 1e-9)
        assert np.all(q >= lo + margin - 0.005) and np.all(q <= hi - margin + 0.005)
        assert np.all(np.abs(c.qdot) <= caps + 1e-9)  # commanded joint speeds
        assert np.all(np.abs(twin.joint_velocities()) <= 1.1 * caps)  # measured
        assert np.linalg.norm(out) <= np.linalg.norm(v) * 1.01 + 1e-6


@pytest.mark.slow
@pytest.mark.parametrize(
    ("task", "goal"), [(t, g) for t in tasks.TASK_NAMES for g in tasks.goal_names(t)]
)
def test_straight_line_reachability(twin: Twin, task: str, goal: str) -> None:
    """From the start pose straight to every goal at 0.1 m/s, clear of the joint limits."""
    twin.reset(task, goal)
    target = tasks.goal_position(task, goal)
    log = drive_to(twin, target, speed=0.1, dt=0.002)
    assert log.final_error_m < 0.002
    assert log.max_line_deviation_m < 0.002
    assert log.max_rotation_deg < 1.0
    assert log.min_scale == 1.0  # no speed cap or limit ramp ever bound
    c = twin.controller.config
    assert log.min_joint_room_rad > c.limit_margin_rad + c.limit_zone_rad


def test_step_is_ik_step_then_physics_step() -> None:
    a, b = Twin(), Twin()
    v = np.array([0.05, -0.03, -0.08])
    for _ in range(100):
        a.step(v, 0.004)
        for _ in range(2):
            b.ik_step(v)
            b.physics_step()
    assert a.time == b.time
    np.testing.assert_array_equal(a.data.qpos, b.data.qpos)
    np.testing.assert_array_equal(a.data.qvel, b.data.qvel)
    np.testing.assert_array_equal(a.data.ctrl, b.data.ctrl)


def test_deterministic(twin: Twin) -> None:
    """The same commands from reset give the same trajectory, bit for bit."""
    rng = np.random.default_rng(7)
    commands = rng.uniform(-0.1, 0.1, size=(450, 3))

    def run(probe: bool) -> np.ndarray:
        twin.reset("golf_ball", "near")
        out = []
        for i, v in enumerate(commands):
            if i == 50:
                twin.start_grasp()  # runs ~3.3 s, then the commands drive again
            twin.step(v, 0.01)
            if probe and i % 7 == 0:
                twin.pad_forces()  # reading forces must not disturb the run
            out.append(np.concatenate([twin.data.qpos, twin.data.qvel, [twin.time]]))
        assert twin.grasp_phase.finished
        return np.array(out)

    first = run(probe=False)
    twin.reset("pringles", "default")  # another task in between
    twin.step(np.array([0.1, 0.0, 0.0]), 0.1)
    np.testing.assert_array_equal(run(probe=True), first)


def test_zero_command_holds_still(twin: Twin) -> None:
    for _ in range(100):
        twin.step(np.zeros(3), 0.01)
    np.testing.assert_allclose(twin.tcp_position(), tasks.START_TCP_POSITION, atol=1e-4)
    assert np.max(np.abs(twin.joint_velocities())) < 1e-3


def test_bad_arguments(twin: Twin) -> None:
    with pytest.raises(ValueError, match="multiple of the timestep"):
        twin.step(np.zeros(3), 0.003)
    with pytest.raises(ValueError, match="multiple of the timestep"):
        twin.step(np.zeros(3), 0.0)
    with pytest.raises(ValueError, match="finite"):
        twin.step(np.array([np.nan, 0.0, 0.0]), 0.002)
    with pytest.raises(ValueError):
        twin.step(np.zeros(2), 0.002)


def test_state_accessors_return_copies(twin: Twin) -> None:
    p = twin.tcp_position()
    p[:] = 0.0
    q = twin.joint_positions()
    q[:] = 0.0
    assert np.linalg.norm(twin.tcp_position()) > 0.3
    np.testing.assert_allclose(twin.joint_positions(), tasks.START_JOINT_POSITIONS)
    assert twin.tcp_quaternion().shape == (4,)
    assert twin.joint_velocities().shape == (7,)
    assert twin.object_position().shape == (3,)
    assert isinstance(twin.gripper_opening(), float)


@pytest.mark.slow
@pytest.mark.parametrize(
    "corner",
    list(itertools.product(*zip(tasks.WORKSPACE_MIN, tasks.WORKSPACE_MAX, strict=True))),
    ids=lambda c: ",".join(f"{v:.3f}" for v in c),
)
def test_workspace_corners_are_reachable(twin: Twin, corner: tuple[float, ...]) -> None:
    """Every corner of the safety box is reached straight from the start pose, no limit bound."""
    twin.reset("tomato_paste", "default")
    # Move the can out of the way (it would stand in the path to some corners).
    a = twin.model.jnt_qposadr[twin.model.joint("object_free").id]
    twin.data.qpos[a : a + 3] = (0.2, 0.45, tasks.TOMATO_PASTE.centre_height_m)
    mujoco.mj_forward(twin.model, twin.data)
    log = drive_to(twin, np.array(corner), speed=0.1, dt=0.01)
    assert log.final_error_m < 0.001
    assert log.min_scale == 1.0
    assert log.max_rotation_deg < 1.0
