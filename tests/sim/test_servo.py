"""The twin's servo: the measured TCP speed never exceeds the command's, and nothing winds up.

Bounds from the study: commands are at most v_max = 0.1 m/s; the arm's measured TCP speed
must stay within 5 % of it at every physics step (issue cases 1 and 2).
"""

from __future__ import annotations

import numpy as np
import pytest

from sim import tasks
from sim.twin import Twin

V_MAX = 0.1
BOUND = 1.05 * V_MAX
DT = 0.002


def _run(twin: Twin, commands: list[np.ndarray]) -> float:
    """Step each command for one timestep; the largest measured TCP speed (m/s)."""
    worst = 0.0
    for v in commands:
        twin.step(v, DT)
        worst = max(worst, float(np.linalg.norm(twin.tcp_velocity())))
    return worst


def test_tcp_velocity_is_the_sites_velocity(twin: Twin) -> None:
    """tcp_velocity() matches the TCP's finite-difference velocity while moving."""
    v = np.array([0.03, -0.05, 0.04])
    for _ in range(100):
        twin.step(v, DT)
    p0 = twin.tcp_position()
    v0 = twin.tcp_velocity()
    twin.step(v, DT)
    fd = (twin.tcp_position() - p0) / DT
    np.testing.assert_allclose(v0, fd, atol=2e-3)
    np.testing.assert_allclose(twin.tcp_velocity(), v, atol=2e-3)


@pytest.mark.parametrize(
    "v",
    [np.array([0.0, 0.0, V_MAX]), np.array([0.0, -V_MAX, 0.0]), np.array([V_MAX, 0.0, 0.0])],
    ids=["+z", "-y", "+x"],
)
def test_from_rest_full_speed_does_not_overshoot(twin: Twin, v: np.ndarray) -> None:
    """cylinder/far, from rest, full speed (the issue's example reached 0.119 m/s)."""
    twin.reset("cylinder", "far")
    worst = _run(twin, [v] * 150)
    assert worst <= BOUND
    np.testing.assert_allclose(twin.tcp_velocity(), v, atol=0.003)  # and it gets there


def test_reversals_and_turns_do_not_overshoot(twin: Twin) -> None:
    """Full-speed reversals, right-angle turns and stops (old servo: up to 0.134 m/s)."""
    twin.reset("cylinder", "far")
    ex, ey, ez = np.eye(3) * V_MAX
    legs = [ey, -ey, ex, np.zeros(3), -ex, ez, -ex, -ez, ey, ex + ey]
    commands = [leg for leg in legs for _ in range(80)]
    commands[-80:] = [(ex + ey) / np.sqrt(2.0)] * 80
    assert _run(twin, commands) <= BOUND


def test_random_jumps_do_not_overshoot(twin: Twin) -> None:
    """Random full-speed directions held 1-40 steps, with stops (old servo: 0.131 m/s)."""
    rng = np.random.default_rng(0)
    twin.reset("cylinder", "far")
    commands: list[np.ndarray] = []
    while len(commands) < 2000:
        d = rng.normal(size=3)
        d *= V_MAX * float(rng.choice([0.0, 1.0])) / np.linalg.norm(d)
        commands += [d] * int(rng.integers(1, 40))
    # keep inside the reachable region: a bounded random walk around the start pose
    assert _run(twin, commands[:2000]) <= BOUND
    assert np.all(np.abs(twin.tcp_position() - tasks.START_TCP_POSITION) < 0.3)


def test_blocked_on_the_table_no_windup(twin: Twin) -> None:
    """Pressed down onto the table, the targets stay with the arm; coming free is no burst.

    The old servo let the targets run 0.05 rad ahead and released at up to 0.23 m/s.
    """
    twin.reset("cylinder", "far")
    down = np.array([0.0, 0.0, -V_MAX])
    for _ in range(2000):  # 4 s down from z = 0.40 m: on the table after about 3.6 s
        twin.step(down, DT)
    z_blocked = twin.tcp_position()[2]
    windup = 0.0
    for _ in range(500):
        twin.step(down, DT)
        windup = max(windup, float(np.max(np.abs(twin.joint_targets() - twin.joint_positions()))))
    assert abs(twin.tcp_position()[2] - z_blocked) < 0.003  # blocked: not moving down
    assert float(np.linalg.norm(twin.tcp_velocity())) < 0.01
    assert windup <= twin.controller.config.windup_rad + 1e-3
    worst = 0.0
    for v in ([V_MAX, 0.0, 0.0], [0.0, V_MAX, 0.0], [0.0, 0.0, V_MAX], [0.0, 0.0, 0.0]):
        worst = max(worst, _run(twin, [np.array(v)] * 150))
    assert worst <= BOUND
