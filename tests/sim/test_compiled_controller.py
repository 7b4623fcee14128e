"""The compiled Cartesian controller computes what its plain numpy/Python form computed.

``tests/sim/reference_cartesian.py`` is the step as it was before its numerics were
compiled. Both run on the real twin through the same commands: step by step from the
same state (each controller keeps its own state) they agree to 1e-9, and run apart
for a few seconds the trajectories agree to 1e-6. The scenarios are checked to reach
the branches they are named after (singular pose, joint limit, table contact, the
acceleration limit), so a scenario that stops exercising its branch fails.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import mujoco
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sim import cartesian, scene, tasks
from sim.cartesian import CartesianVelocityController
from sim.twin import Twin
from tests.sim.reference_cartesian import ReferenceCartesianController

DT = 0.002
V_MAX = 0.1
STEP_TOL = 1e-9
TRAJECTORY_TOL = 1e-6

Leg = tuple[tuple[float, float, float], int]


def _commands(legs: Iterable[Leg]) -> Iterator[np.ndarray]:
    for v, n in legs:
        arr = np.array(v, dtype=float)
        for _ in range(n):
            yield arr


def _reference(twin: Twin) -> ReferenceCartesianController:
    """A reference controller for the twin's current task, reset like the twin's own."""
    ref = ReferenceCartesianController(
        twin.model,
        site=scene.TCP_SITE,
        joints=scene.ARM_JOINTS,
        actuators=scene.ARM_JOINTS,
        config=twin.controller_config,
    )
    ref.reset(twin.data, q_rest=tasks.START_JOINT_POSITIONS)
    ref.quat_ref[:] = tasks.START_TCP_QUATERNION
    return ref


@dataclass
class Reached:
    """What a run went through (to check that a scenario reaches its branch)."""

    min_scale: float = 1.0
    min_manipulability: float = np.inf
    accel_bound_steps: int = 0
    hold_at_windup_steps: int = 0
    steps: int = 0


def _lockstep(twin: Twin, legs: Iterable[Leg]) -> Reached:
    """Step the twin with its controller; before each step the reference controller steps
    from a copy of the same state. Asserts they agree; returns what the run reached."""
    c: CartesianVelocityController = twin.controller
    ref = _reference(twin)
    m, d = twin.model, twin.data
    d_ref = mujoco.MjData(m)
    accel_dv = c.config.accel_limit_rad_s2 * DT
    reached = Reached()
    for v in _commands(legs):
        mujoco.mj_copyData(d_ref, m, d)
        qdot_prev = c.qdot.copy()
        got = c.step(m, d, v, DT).copy()
        want = ref.step(m, d_ref, v, DT).copy()
        k = reached.steps
        np.testing.assert_allclose(d.ctrl, d_ref.ctrl, rtol=0, atol=STEP_TOL, err_msg=f"ctrl {k}")
        np.testing.assert_allclose(c.q_ref, ref.q_ref, rtol=0, atol=STEP_TOL, err_msg=f"q_ref {k}")
        np.testing.assert_allclose(c.qdot, ref.qdot, rtol=0, atol=STEP_TOL, err_msg=f"qdot {k}")
        np.testing.assert_allclose(got, want, rtol=0, atol=STEP_TOL, err_msg=f"v_commanded {k}")
        np.testing.assert_allclose(c.p_ref, ref.p_ref, rtol=0, atol=STEP_TOL, err_msg=f"p_ref {k}")
        assert abs(c.last_scale - ref.last_scale) <= STEP_TOL, k
        assert abs(c.last_manipulability - ref.last_manipulability) <= STEP_TOL, k
        reached.min_scale = min(reached.min_scale, c.last_scale)
        reached.min_manipulability = min(reached.min_manipulability, c.last_manipulability)
        if float(np.max(np.abs(c.qdot - qdot_prev))) >= accel_dv * (1.0 - 1e-9):
            reached.accel_bound_steps += 1
        tcp = d.site_xpos[twin._s.site_id]
        if float(np.max(np.abs(c.p_ref - tcp))) >= c.config.position_windup_m * 0.99:
            reached.hold_at_windup_steps += 1
        reached.steps += 1
        mujoco.mj_step2(m, d)
        mujoco.mj_step1(m, d)
    return reached


def _random_legs(seed: int, steps: int) -> list[Leg]:
    """Random full-speed directions held 1-40 steps, with stops (binds the accel limit)."""
    rng = np.random.default_rng(seed)
    legs: list[Leg] = []
    total = 0
    while total < steps:
        d = rng.normal(size=3)
        d *= V_MAX * float(rng.choice([0.0, 0.5, 1.0])) / np.linalg.norm(d)
        n = int(rng.integers(1, 40))
        legs.append(((float(d[0]), float(d[1]), float(d[2])), n))
        total += n
    return legs


def test_free_motion_with_jumps_matches_the_reference(twin: Twin) -> None:
    twin.reset("cylinder", "far")
    reached = _lockstep(twin, _random_legs(0, 1500))
    assert reached.accel_bound_steps > 20  # the acceleration limit bound often


def test_stretched_out_singular_pose_matches_the_reference(twin: Twin) -> None:
    """Driven out along +x beyond the arm's reach: the singular damping blends in."""
    twin.reset("cylinder", "far")
    reached = _lockstep(twin, [((V_MAX, 0.0, 0.0), 2500)])
    threshold = twin.controller.config.manipulability_threshold
    assert reached.min_manipulability < 0.7 * threshold
    assert reached.hold_at_windup_steps > 100  # stuck at the reach: the hold at its bound


def test_joint_limits_match_the_reference(twin: Twin) -> None:
    """Driven in -x and then up: the joint-limit ramps and speed caps scale the command."""
    twin.reset("cylinder", "far")
    reached = _lockstep(twin, [((-V_MAX, 0.0, 0.0), 2500), ((0.0, 0.0, V_MAX), 1500)])
    assert reached.min_scale < 0.05


def test_pressing_on_the_table_matches_the_reference(twin: Twin) -> None:
    """Pressed down on the table, then pulled free sideways and up."""
    twin.reset("cylinder", "far")
    legs: list[Leg] = [
        ((0.0, 0.0, -V_MAX), 2300),
        ((V_MAX, 0.0, 0.0), 150),
        ((0.0, 0.0, V_MAX), 150),
    ]
    reached = _lockstep(twin, legs)
    assert reached.hold_at_windup_steps > 50  # blocked: p_ref at its windup bound


def test_grasp_matches_the_reference(twin: Twin) -> None:
    """The twin's own grasp drives the controller; both controllers see its commands."""
    twin.reset("tomato_paste", "default")
    c = twin.controller
    ref = _reference(twin)
    m, d = twin.model, twin.data
    d_ref = mujoco.MjData(m)
    assert twin.start_grasp()
    steps = 0
    while twin.grasp_phase.running and steps < 5000:
        twin._grasp_update()
        v = twin._grasp_v.copy() if twin.grasp_phase.running else np.zeros(3)
        mujoco.mj_copyData(d_ref, m, d)
        got = c.step(m, d, v, DT).copy()
        want = ref.step(m, d_ref, v, DT)
        np.testing.assert_allclose(d.ctrl, d_ref.ctrl, rtol=0, atol=STEP_TOL)
        np.testing.assert_allclose(got, want, rtol=0, atol=STEP_TOL)
        twin.physics_step()
        steps += 1
    assert not twin.grasp_phase.running


@pytest.mark.parametrize("task", ["cylinder", "tomato_paste"])
def test_trajectories_run_apart_agree(task: str) -> None:
    """Two twins, one per controller, run 3 s apart: the joints agree to 1e-6 rad."""
    a, b = Twin(), Twin()
    goal = tasks.goal_names(task)[0]
    a.reset(task, goal)
    b.reset(task, goal)
    ref = _reference(b)
    mb, db = b.model, b.data
    for v in _commands(_random_legs(7, 1500)):
        a.step(v, DT)
        ref.step(mb, db, v, DT)
        mujoco.mj_step2(mb, db)
        mujoco.mj_step1(mb, db)
    np.testing.assert_allclose(a.data.qpos, db.qpos, rtol=0, atol=TRAJECTORY_TOL)
    np.testing.assert_allclose(a.data.qvel, db.qvel, rtol=0, atol=100 * TRAJECTORY_TOL)
    np.testing.assert_allclose(a.controller.p_ref, ref.p_ref, rtol=0, atol=TRAJECTORY_TOL)


_speed = st.floats(-V_MAX, V_MAX, allow_nan=False, allow_infinity=False)
_legs = st.lists(
    st.tuples(st.tuples(_speed, _speed, _speed), st.integers(1, 120)), min_size=1, max_size=8
)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(legs=_legs)
def test_any_command_sequence_matches_the_reference(legs: list[Leg]) -> None:
    twin = Twin()
    twin.reset("cylinder", "far")
    _lockstep(twin, legs)


def test_a_view_or_list_command_matches_an_array_command(twin: Twin) -> None:
    """The step takes any float (3,) sequence: a strided view and a list give the same."""
    twin.reset("cylinder", "far")
    c = twin.controller
    m, d = twin.model, twin.data
    d2 = mujoco.MjData(m)
    mujoco.mj_copyData(d2, m, d)
    big = np.zeros(6)
    big[::2] = (0.03, -0.02, 0.01)
    want = c.step(m, d, np.array([0.03, -0.02, 0.01]), DT).copy()
    ctrl = d.ctrl.copy()
    twin.reset("cylinder", "far")
    got = c.step(m, d2, big[::2], DT).copy()
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(d2.ctrl, ctrl)
    twin.reset("cylinder", "far")
    got = c.step(m, twin.data, [0.03, -0.02, 0.01], DT).copy()
    np.testing.assert_array_equal(got, want)
    # ... through the one compiled version of each kernel (none compiled at a tick)
    assert len(cartesian._step_to_error.signatures) == 1
    assert len(cartesian._step_from_force.signatures) == 1


def test_step_refuses_a_velocity_that_is_not_a_3_vector(twin: Twin) -> None:
    c, m, d = twin.controller, twin.model, twin.data
    for bad in (np.zeros((1, 3)), np.zeros(4), [[0.0, 0.0, 0.0]]):
        with pytest.raises(ValueError, match="3-vector"):
            c.step(m, d, bad, DT)  # type: ignore[arg-type]


def test_the_step_calls_the_compiled_kernels_it_was_built_for(twin: Twin) -> None:
    """The step skips numba's dispatcher: the direct calls compute what the dispatcher's do."""
    assert cartesian._step_to_error_fast is not cartesian._step_to_error
    assert cartesian._step_from_force_fast is not cartesian._step_from_force
    twin.reset("cylinder", "far")
    c, m, d = twin.controller, twin.model, twin.data
    st0 = c._st.copy()
    c.step(m, d, np.array([0.05, -0.02, 0.01]), DT)
    direct_st, direct_ctrl = c._st.copy(), d.ctrl[:7].copy()
    c._st[:] = st0
    qm, vm, ctrl, xmat, xpos = c._bound
    par, st, wk, jac, err, merr = c._kernel_args
    v = np.array([0.05, -0.02, 0.01])
    mujoco.mj_jacSite(m, d, c._jacp, c._jacr, c._site_id)
    cartesian._step_to_error(par, st, wk, qm, vm, xmat, xpos, jac, v, err, DT)
    mujoco.mj_mulM(m, d, merr, err)
    cartesian._step_from_force(par, st, wk, qm, vm, ctrl, err, merr, v, DT)
    assert c._st.tobytes() == direct_st.tobytes()
    assert d.ctrl[:7].tobytes() == direct_ctrl.tobytes()
