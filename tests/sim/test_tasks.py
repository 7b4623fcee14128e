"""The task data: names, goals, start pose and workspace box (no physics)."""

from __future__ import annotations

import numpy as np
import pytest

from sim import tasks
from sim.errors import SimError, UnknownTaskError


def test_task_names() -> None:
    assert tasks.TASK_NAMES == ("pringles", "holder", "tomato_paste", "cylinder", "golf_ball")
    assert tasks.EXPERIMENTAL_TASKS == ("cylinder", "golf_ball")
    assert tasks.TRAINING_TASKS == ("pringles", "holder", "tomato_paste")


@pytest.mark.parametrize("task", tasks.TASK_NAMES)
def test_goal_names(task: str) -> None:
    expected = ("near", "far") if task in tasks.EXPERIMENTAL_TASKS else ("default",)
    assert tasks.goal_names(task) == expected


@pytest.mark.parametrize(
    ("task", "goal"), [(t, g) for t in tasks.TASK_NAMES for g in tasks.goal_names(t)]
)
def test_goal_is_in_front_of_the_object(task: str, goal: str) -> None:
    p = tasks.goal_position(task, goal)
    assert p.shape == (3,)
    x, y = tasks.object_xy(task, goal)
    obj = tasks.get_task(task).object
    # The goal is on the -x side of the object, at grasp height, straight in front of it.
    assert p[0] == pytest.approx(x - tasks.APPROACH_DISTANCE_M - obj.grasp_depth_m)
    assert p[1] == pytest.approx(y)
    assert p[2] == pytest.approx(obj.grasp_height_m)
    # The grasp motion and the start pose lie inside the workspace box.
    grasp = tasks.grasp_position(task, goal)
    np.testing.assert_allclose(grasp - p, [tasks.APPROACH_DISTANCE_M, 0, 0], atol=1e-12)
    for q in (p, grasp, tasks.START_TCP_POSITION):
        assert np.all(q >= tasks.WORKSPACE_MIN) and np.all(q <= tasks.WORKSPACE_MAX)
    lifted = grasp + np.array([0, 0, tasks.LIFT_HEIGHT_M])
    assert np.all(lifted <= tasks.WORKSPACE_MAX)


def test_goal_near_is_closer_than_far() -> None:
    for task in tasks.EXPERIMENTAL_TASKS:
        near = np.linalg.norm(tasks.goal_position(task, "near")[:2])
        far = np.linalg.norm(tasks.goal_position(task, "far")[:2])
        assert near < far


def test_start_and_workspace() -> None:
    assert tasks.START_TCP_POSITION.shape == (3,)
    assert tasks.START_JOINT_POSITIONS.shape == (7,)
    assert np.all(tasks.START_TCP_POSITION > tasks.WORKSPACE_MIN)
    assert np.all(tasks.START_TCP_POSITION < tasks.WORKSPACE_MAX)
    # Above the table with room for the gripper body (it reaches 37.5 mm below the TCP).
    assert tasks.WORKSPACE_MIN[2] >= 0.045
    with pytest.raises(ValueError):
        tasks.START_TCP_POSITION[0] = 1.0  # read-only


def test_object_sizes_are_realistic() -> None:
    assert tasks.PRINGLES.size_m == pytest.approx((0.0375, 0.23))
    assert tasks.GOLF_BALL.size_m[0] * 2 == pytest.approx(0.04267)
    assert tasks.GOLF_BALL.mass_kg == pytest.approx(0.0459)
    assert tasks.HOLDER.size_m[1] < 0.08  # graspable width
    for obj in (tasks.PRINGLES, tasks.TOMATO_PASTE, tasks.CYLINDER):
        assert 2 * obj.size_m[0] < 0.085  # fits the open 2F-85
    # The golf ball's centre is high enough for the gripper body to clear the table.
    assert tasks.GOLF_BALL.grasp_height_m > 0.06


def test_unknown_task_and_goal() -> None:
    with pytest.raises(UnknownTaskError, match="known tasks: pringles, holder") as exc:
        tasks.goal_names("banana")
    assert isinstance(exc.value, KeyError) and isinstance(exc.value, SimError)
    with pytest.raises(UnknownTaskError, match="its goals: near, far"):
        tasks.goal_position("cylinder", "default")
