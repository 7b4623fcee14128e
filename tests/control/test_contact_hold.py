"""The envelope in contact: the three situations the limits bench still found (issue 14).

Each case restores the twin's state a moment before a violation the million-tick run
``soalab bench limits --ticks 1000000 --seed 0`` found (chunks 36, 29 and 0 of
``chunk_jobs(1000000, 0)``, captured before the servo's Cartesian hold) and replays
the loop's commands of that run for a few hundred ticks through the box rule on the
live TCP, as the loop does. Before the hold the box case slid 7.4 mm out through the
+x face and the arm coasted 220 ms after the stale stop; both pass now. The held
cylinder came free at 0.115 m/s before the hold and at 0.125 m/s with it: that case
is not fixed (an expected failure, strict, so a fix shows up).
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from backend.control.limits import WORKSPACE_BRAKE_S, brake_to_workspace3
from backend.control.loop import LoopConfig
from sim import tasks
from sim.twin import Twin

CASES = np.load(Path(__file__).parent / "data" / "contact_cases.npz")
CONFIG = LoopConfig()
PERIOD = CONFIG.period_s
V_BOUND = 1.05 * CONFIG.v_max
V_REST = 0.02 * CONFIG.v_max
BOX_TOLERANCE_M = 0.001
LO, HI = CONFIG.workspace.lo, CONFIG.workspace.hi


def replay(twin: Twin, case: str) -> np.ndarray:
    """Restore ``case``'s state, replay its commands; TCP positions after each tick (m)."""
    task, goal = (str(s) for s in CASES[f"{case}_scene"])
    twin.reset(task, goal)
    m, d = twin.model, twin.data
    d.qpos[:] = CASES[f"{case}_qpos"]
    d.qvel[:] = CASES[f"{case}_qvel"]
    d.act[:] = CASES[f"{case}_act"]
    d.ctrl[:] = CASES[f"{case}_ctrl"]
    d.qacc_warmstart[:] = CASES[f"{case}_warm"]
    d.mocap_pos[:] = CASES[f"{case}_mocap"]
    mujoco.mj_forward(m, d)
    twin.controller.reset(d, q_rest=tasks.START_JOINT_POSITIONS)
    twin.controller.quat_ref[:] = CASES[f"{case}_quat_ref"]
    positions = [twin.tcp_position()]
    for cmd in CASES[f"{case}_cmds"]:
        p = positions[-1]
        v, _ = brake_to_workspace3(
            tuple(cmd.tolist()), tuple(p.tolist()), CONFIG.workspace, WORKSPACE_BRAKE_S
        )
        twin.step(np.array(v), PERIOD)
        positions.append(twin.tcp_position())
    return np.array(positions)


def speeds(positions: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(positions, axis=0), axis=1) / PERIOD


def excursion_m(positions: np.ndarray) -> np.ndarray:
    below = np.maximum(0.0, np.array(LO) - positions)
    above = np.maximum(0.0, positions - np.array(HI))
    return np.linalg.norm(below + above, axis=1)


@pytest.fixture(scope="module")
def twin() -> Twin:
    return Twin()


def test_a_closed_gripper_pressed_on_the_table_does_not_slide_out_of_the_box(twin):
    """Chunk 36, tomato_paste: failed grasp, closed gripper pushed -z onto the table at
    the +x face; the box rule commands nothing in +x, and the arm once slid out anyway."""
    p = replay(twin, "box")
    assert p[:, 0].max() >= HI[0] - 0.001  # it is at the face
    out = excursion_m(p)
    assert out.max() <= BOX_TOLERANCE_M, f"{out.max() * 1e3:.2f} mm out at tick {out.argmax()}"


@pytest.mark.xfail(
    strict=True,
    reason="known limit: the Cartesian hold does not bound the release of a held object "
    "pressed on the table (0.125 m/s here, 0.115 before the hold); see README Known limits",
)
def test_a_held_cylinder_pressed_on_the_table_does_not_come_free_too_fast(twin):
    """Chunk 29, cylinder held near the table, a command that changes at every tick."""
    v = speeds(replay(twin, "speed"))
    assert v.max() <= V_BOUND, f"{v.max():.4f} m/s at tick {int(v.argmax()) + 1}"
    assert v.max() >= 0.05  # it does move


def test_after_a_stale_stop_the_arm_in_contact_comes_to_rest_in_time(twin):
    """Chunk 0, holder: a failed grasp's gripper on the table when the input goes stale."""
    v = speeds(replay(twin, "brake"))
    stale = np.flatnonzero(CASES["brake_stale"])
    i0 = int(stale[0])
    i1 = i0 + int(np.argmin(CASES["brake_stale"][i0:]))  # the input comes back here
    assert np.all(CASES["brake_cmds"][i0:i1] == 0.0) and v[i0 - 1] > V_REST  # moving at the stop
    rest = np.flatnonzero(v[i0:i1] <= V_REST)
    assert rest.size, f"never at rest, last speed {v[-1]:.4f} m/s"
    to_rest_s = float(rest[0]) * PERIOD
    bound_s = CONFIG.input_timeout_s + PERIOD
    assert to_rest_s <= bound_s + 1e-9, f"rest after {to_rest_s * 1e3:.0f} ms of braking"
