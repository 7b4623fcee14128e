"""``Twin.read_all`` reads what the single accessors read, as copies."""

from __future__ import annotations

import numpy as np

from sim.twin import Twin


def test_read_all_matches_the_single_accessors(twin: Twin) -> None:
    twin.reset("tomato_paste", "default")
    for _ in range(60):  # moving, so that every value is non-trivial
        twin.step(np.array([0.05, -0.03, 0.02]), 0.002)
    t, p, quat, q, dq, opening, v = twin.read_all()
    assert t == twin.time
    np.testing.assert_array_equal(p, twin.tcp_position())
    np.testing.assert_array_equal(quat, twin.tcp_quaternion())
    np.testing.assert_array_equal(q, twin.joint_positions())
    np.testing.assert_array_equal(dq, twin.joint_velocities())
    assert opening == twin.gripper_opening()
    np.testing.assert_array_equal(v, twin.tcp_velocity())
    assert float(np.linalg.norm(v)) > 0.01
    # copies: stepping on does not change what was read
    kept = [a.copy() for a in (p, quat, q, dq, v)]
    twin.step(np.array([0.05, -0.03, 0.02]), 0.002)
    for a, b in zip((p, quat, q, dq, v), kept, strict=True):
        np.testing.assert_array_equal(a, b)
    obj_p, obj_q = twin.object_position(), twin.object_quaternion()
    np.testing.assert_array_equal(obj_p, twin.data.xpos[twin._s.object_body])
    np.testing.assert_array_equal(obj_q, twin.data.xquat[twin._s.object_body])
    obj_p[:] = 0.0
    assert np.any(twin.object_position() != 0.0)


def test_read_tick_holds_what_the_single_accessors_read(twin: Twin) -> None:
    twin.reset("cylinder", "near")
    for _ in range(60):
        twin.step(np.array([0.04, 0.03, -0.02]), 0.002)
    t, p, quat, q, dq, v, opening, phase, succeeded, first_close, obj_p, obj_q = twin.read_tick()
    assert t == twin.time
    np.testing.assert_array_equal(p, twin.tcp_position())
    np.testing.assert_array_equal(quat, twin.tcp_quaternion())
    np.testing.assert_array_equal(q, twin.joint_positions())
    np.testing.assert_array_equal(dq, twin.joint_velocities())
    np.testing.assert_array_equal(v, twin.tcp_velocity())
    assert opening == twin.gripper_opening()
    assert (phase, succeeded, first_close) == (
        twin.grasp_phase,
        twin.grasp_succeeded,
        twin.grasp_first_close,
    )
    np.testing.assert_array_equal(obj_p, twin.object_position())
    np.testing.assert_array_equal(obj_q, twin.object_quaternion())
    arrays = (p, quat, q, dq, v, obj_p, obj_q)
    kept = [a.copy() for a in arrays]
    twin.step(np.array([0.04, 0.03, -0.02]), 0.002)
    for a, b in zip(arrays, kept, strict=True):  # copies, not views of the simulation
        np.testing.assert_array_equal(a, b)
