"""The grasp action: approach 5 cm, close, lift 5 cm; success only when the object is held."""

from __future__ import annotations

import numpy as np
import pytest

from sim import scene, tasks
from sim.twin import GraspConfig, GraspPhase, Twin

from ._helpers import drive_to, run_grasp

GOALS = [(t, g) for t in tasks.TASK_NAMES for g in tasks.goal_names(t)]


def _robot_table_contacts(twin: Twin) -> int:
    m, d = twin.model, twin.data
    table = m.geom(scene.TABLE_GEOM).id
    obj = m.body(scene.OBJECT_BODY).id
    n = 0
    for i in range(d.ncon):
        g1, g2 = int(d.contact[i].geom1), int(d.contact[i].geom2)
        if table in (g1, g2):
            other = g2 if g1 == table else g1
            if m.geom_bodyid[other] != obj:
                n += 1
    return n


@pytest.mark.slow
@pytest.mark.parametrize(("task", "goal"), GOALS)
def test_grasp_succeeds_from_every_goal(twin: Twin, task: str, goal: str) -> None:
    twin.reset(task, goal)
    assert drive_to(twin, tasks.goal_position(task, goal), dt=0.01).final_error_m < 0.001
    assert twin.grasp_phase is GraspPhase.IDLE and twin.grasp_succeeded is None
    obj_z = twin.object_position()[2]
    tcp0 = twin.tcp_position()
    assert twin.start_grasp()
    assert twin.grasp_phase is GraspPhase.APPROACH
    phases = [twin.grasp_phase]
    c = twin.controller.config
    while twin.grasp_phase.running:
        twin.step(np.zeros(3), 0.01)
        if twin.grasp_phase is not phases[-1]:
            phases.append(twin.grasp_phase)
        assert _robot_table_contacts(twin) == 0  # the gripper body clears the table
        q = twin.joint_positions()
        room = np.minimum(
            q - twin.controller.joint_range[:, 0], twin.controller.joint_range[:, 1] - q
        )
        assert np.all(room > c.limit_margin_rad + c.limit_zone_rad)
    assert phases == [GraspPhase.APPROACH, GraspPhase.CLOSE, GraspPhase.LIFT, GraspPhase.SUCCEEDED]
    assert twin.grasp_succeeded is True
    lifted = twin.tcp_position() - tcp0
    np.testing.assert_allclose(
        lifted, [tasks.APPROACH_DISTANCE_M, 0, tasks.LIFT_HEIGHT_M], atol=3e-3
    )
    assert twin.object_position()[2] - obj_z > 0.04
    left, right = twin.pad_forces()
    assert min(left, right) > twin.grasp_config.min_pad_force_n
    width = (
        2 * tasks.get_task(task).object.size_m[0] if task != "holder" else tasks.HOLDER.size_m[1]
    )
    assert twin.gripper_opening() == pytest.approx(width, abs=0.003)  # parallel pinch
    assert not any(w.number for w in twin.data.warning)  # no MuJoCo warnings
    assert not twin.start_grasp()  # only once per reset


@pytest.mark.slow
@pytest.mark.parametrize("offset_y", [0.03, -0.03], ids=["+3cm", "-3cm"])
@pytest.mark.parametrize(("task", "goal"), GOALS)
def test_grasp_fails_from_3cm_off_to_the_side(
    twin: Twin, task: str, goal: str, offset_y: float
) -> None:
    twin.reset(task, goal)
    target = tasks.goal_position(task, goal) + np.array([0.0, offset_y, 0.0])
    assert drive_to(twin, target, dt=0.01).final_error_m < 0.001
    run_grasp(twin)
    assert twin.grasp_phase is GraspPhase.FAILED
    assert twin.grasp_succeeded is False


def test_user_commands_are_ignored_during_the_grasp(twin: Twin) -> None:
    twin.reset("cylinder", "near")
    drive_to(twin, tasks.goal_position("cylinder", "near"), dt=0.01)
    p0 = twin.tcp_position()
    assert twin.start_grasp()
    assert not twin.start_grasp()  # already running
    out = twin.step(np.array([0.0, 0.3, 0.0]), 0.2)  # would move 6 cm sideways
    # What was sent is the grasp's own command (along +x), not the user's.
    assert out[1] == pytest.approx(0.0, abs=1e-3)
    assert 0.0 < out[0] <= twin.grasp_config.approach_speed_m_s + 1e-9
    assert abs(twin.tcp_position()[1] - p0[1]) < 1e-3
    assert twin.tcp_position()[0] > p0[0] + 0.005  # approaching along +x instead
    while twin.grasp_phase.running:
        twin.step(np.array([0.0, 0.3, 0.0]), 0.05)
    assert twin.grasp_succeeded is True
    # After the grasp, commands drive the arm again (carrying the object).
    out = twin.step(np.array([0.0, 0.0, 0.05]), 0.5)
    assert out[2] > 0.04


def test_grasp_in_empty_air_fails(twin: Twin) -> None:
    twin.reset("tomato_paste", "default")  # object far ahead of the start pose
    run_grasp(twin)
    assert twin.grasp_succeeded is False
    assert twin.gripper_opening() < 0.005  # closed on nothing
    twin.reset("tomato_paste", "default")
    assert twin.grasp_phase is GraspPhase.IDLE and twin.grasp_succeeded is None
    assert twin.gripper_opening() == pytest.approx(0.085, abs=0.002)


def test_the_first_closing_verdict_is_judged_when_the_gripper_has_closed(twin: Twin) -> None:
    twin.reset("cylinder", "near")
    drive_to(twin, tasks.goal_position("cylinder", "near"), dt=0.01)
    assert twin.grasp_first_close is None
    assert twin.start_grasp()
    while twin.grasp_phase is not GraspPhase.LIFT:
        assert twin.grasp_first_close is None  # not closed yet
        twin.step(np.zeros(3), 0.01)
    assert twin.grasp_first_close is True
    while twin.grasp_phase.running:
        twin.step(np.zeros(3), 0.01)
    assert twin.grasp_succeeded is True and twin.grasp_first_close is True
    twin.reset("cylinder", "near")
    assert twin.grasp_first_close is None


def test_closing_on_empty_air_is_no_first_closing_success(twin: Twin) -> None:
    twin.reset("tomato_paste", "default")  # object far ahead of the start pose
    run_grasp(twin)
    assert twin.grasp_first_close is False and twin.grasp_succeeded is False


def test_the_two_verdicts_are_judged_apart() -> None:
    # An object that cannot rise enough for "held and rose" is still inside the gripper
    # after its first closing: the paper's criterion and the twin's disagree.
    twin = Twin(grasp_config=GraspConfig(min_object_rise_fraction=1.5))
    twin.reset("cylinder", "near")
    drive_to(twin, tasks.goal_position("cylinder", "near"), dt=0.01)
    run_grasp(twin)
    assert twin.grasp_first_close is True and twin.grasp_succeeded is False
