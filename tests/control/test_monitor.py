"""The envelope monitor on hand-made samples: each bound it checks, caught and not."""

from __future__ import annotations

import math

import numpy as np
import pytest

from backend.bench_limits import bench_limits
from backend.control.loop import LoopConfig
from backend.control.monitor import EnvelopeMonitor, merge_figures
from backend.control.sample import Sample

PERIOD = 0.002
CFG = LoopConfig()


def sample(
    k: int,
    p: tuple[float, float, float] = (0.7, 0.0, 0.3),
    *,
    stale: bool = False,
    age: float = 0.0,
    a_out: tuple[float, float, float] = (0.0, 0.0, 0.0),
    phase: str = "idle",
) -> Sample:
    z3 = np.zeros(3)
    return Sample(
        tick=k,
        t=k * PERIOD,
        alpha=0.0,
        joy_x=0.0,
        joy_y=0.0,
        joy_twist=0.0,
        grasp_button=False,
        input_age=math.inf if stale and age == 0.0 else age,
        a_user=z3,
        a_robot=z3,
        a_out=np.array(a_out),
        v_sent=np.array(a_out),
        v_measured=np.array(a_out),
        theta_d=math.nan,
        p_tcp=np.array(p),
        quat_tcp=np.array([1.0, 0.0, 0.0, 0.0]),
        q=np.zeros(7),
        dq=np.zeros(7),
        gripper_opening=0.085,
        grasp_phase=phase,
        stale_input=stale,
        speed_limited=False,
        workspace_limited=False,
        goal_limited=False,
    )


def run(samples: list[Sample]) -> dict:
    monitor = EnvelopeMonitor(CFG)
    for s in samples:
        monitor.observe(s, "test")
    return monitor.figures()


def moving(k: int, v: float, **kw: object) -> Sample:
    return sample(k, (0.7 + v * k * PERIOD, 0.0, 0.3), **kw)  # type: ignore[arg-type]


def test_speed_is_measured_from_the_positions_and_bounded_at_5_percent_over_v_max():
    ok = run([moving(k, 0.104) for k in range(10)])
    assert ok["max_tcp_speed_m_s"] == pytest.approx(0.104)
    assert ok["violations"] == 0
    fast = run([moving(k, 0.106) for k in range(10)])
    assert fast["violations_by_kind"]["speed"] == 9  # every tick after the first
    assert fast["violation_episodes_by_kind"]["speed"] == 1
    assert [e["kind"] for e in fast["examples"]] == ["speed"]  # one run, one example


def test_excursion_is_the_distance_to_the_box_and_bounded_at_1_mm():
    hi = CFG.workspace.hi
    inside = run([sample(0, (hi[0] + 0.0009, 0.0, 0.3))])
    assert inside["max_box_excursion_mm"] == pytest.approx(0.9)
    assert inside["violations"] == 0
    corner = run([sample(0, (hi[0] + 0.003, hi[1] + 0.004, 0.3))])
    assert corner["max_box_excursion_mm"] == pytest.approx(5.0)
    assert corner["violations_by_kind"]["box"] == 1


def test_a_grasp_that_leaves_the_box_counts_once():
    hi = CFG.workspace.hi
    out = (hi[0] + 0.01, 0.0, 0.3)
    figures = run([sample(0), *(sample(k, out, phase="approach") for k in range(1, 6))])
    assert figures["grasps"] == 1
    assert figures["violations_by_kind"]["grasp_box"] == 1
    assert figures["max_grasp_box_excursion_mm"] == pytest.approx(10.0)


def test_the_stale_stop_counts_from_the_last_fresh_input_to_the_first_zero_command():
    fresh = [moving(k, 0.05, age=k * PERIOD, a_out=(0.05, 0, 0)) for k in range(51)]
    # The input was read at t=0; the loop used it until its age passed the timeout.
    in_time = [
        *fresh[:51],
        *(sample(k, (0.7 + 0.05 * 0.1, 0, 0.3), stale=True, age=k * PERIOD) for k in range(51, 80)),
    ]
    figures = run(in_time)
    assert figures["stale_episodes"] == 1
    assert figures["max_stale_to_stop_ms"] == pytest.approx(102.0)
    assert figures["violations"] == 0
    late = [
        *(moving(k, 0.05, age=k * PERIOD, a_out=(0.05, 0, 0)) for k in range(53)),
        *(
            sample(k, (0.7 + 0.05 * 0.104, 0, 0.3), stale=True, age=k * PERIOD)
            for k in range(53, 80)
        ),
    ]
    assert run(late)["violations_by_kind"]["stale_stop"] == 1


def test_a_stale_tick_that_commands_motion_or_an_arm_that_does_not_brake_is_caught():
    cmd = run([sample(0), sample(1, stale=True, a_out=(0.01, 0.0, 0.0))])
    assert cmd["violations_by_kind"]["stale_command"] == 1
    # The command is zero from tick 1, but the arm keeps moving at 0.05 m/s for 120 ms.
    coasting = [moving(0, 0.05), *(moving(k, 0.05, stale=True) for k in range(1, 62))]
    figures = run(coasting)
    assert figures["violations_by_kind"]["stale_brake"] == 1
    assert figures["max_stale_brake_ms"] > 102.0
    braking = [moving(0, 0.05), *(moving(k, 0.05, stale=True) for k in range(1, 5))]
    braking += [sample(k, tuple(braking[-1].p_tcp), stale=True) for k in range(5, 10)]
    figures = run(braking)
    assert figures["violations"] == 0
    assert figures["max_stale_brake_ms"] == pytest.approx(8.0)


def test_merged_figures_take_maxima_and_sums():
    a = run([moving(k, 0.05) for k in range(5)])
    b = run([moving(k, 0.2) for k in range(3)])
    merged = merge_figures([a, b])
    assert merged["ticks"] == 8
    assert merged["max_tcp_speed_m_s"] == pytest.approx(0.2)
    assert merged["violations"] == a["violations"] + b["violations"] == 2


def test_the_bench_is_a_function_of_its_ticks_and_seed():
    a = bench_limits(1500, seed=5)
    b = bench_limits(1500, seed=5)
    c = bench_limits(1500, seed=6)
    for f in (a, b, c):
        del f["wall_s"]
    assert a == b
    assert a != c
