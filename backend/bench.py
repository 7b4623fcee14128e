"""Benchmarks of the control core: the real-time loop and a simulated trial.

Each returns a plain dict of figures (the CLI prints them, and with ``--json``
as one JSON object); nothing here asserts on time, since absolute timings on a
shared machine are noise. The comparisons that matter are ratios measured in
the same run: the tick against the bare physics-plus-IK floor, simulated time
against wall time.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from backend.control.gc_watch import GcWatch
from backend.control.loop import ControlLoop, LoopConfig, RealTimeClock, RunStats
from backend.control.realtime import (
    CpuWakeupLatency,
    hold_cpu_wakeup_latency,
    raise_thread_priority,
)
from backend.control.sample import Sample
from backend.control.scripted_trial import run_scripted_trial
from backend.inputs.scripted import DialPolicy, ParticipantProfile, ScriptedParticipant
from backend.robots.base import FloatArray
from backend.robots.twin import TwinRobot
from backend.stats import percentiles
from backend.storage.recorder import MemoryRecorder
from sim.tasks import START_TCP_POSITION, goal_position
from sim.twin import Twin

log = logging.getLogger(__name__)


class ProfiledTwinRobot(TwinRobot):
    """The twin driver, timing its IK and its physics separately on every command."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.ik_ns: list[int] = []
        self.physics_ns: list[int] = []

    def _command_velocity(self, v_ee_base: FloatArray, dt: float) -> FloatArray:
        twin = self.twin
        if twin.grasp_phase.running:
            return twin.step(v_ee_base, dt)
        ik = physics = 0
        sent = np.zeros(3)
        for _ in range(round(dt / self.timestep_s)):
            t0 = time.perf_counter_ns()
            sent = twin.ik_step(v_ee_base)
            t1 = time.perf_counter_ns()
            twin.physics_step()
            t2 = time.perf_counter_ns()
            ik += t1 - t0
            physics += t2 - t1
        self.ik_ns.append(ik)
        self.physics_ns.append(physics)
        return sent.copy()  # as TwinRobot does: ik_step's result is the controller's buffer


def measure_floor_ns(
    twin: Twin, steps: int, substeps: int = 1, *, paced_hz: float | None = None
) -> list[int]:
    """Time ``steps`` bare control periods of IK plus physics on ``twin`` (ns each).

    The TCP is driven around a slow circle so the arm moves as in a trial; the
    twin is reset every 2 s of simulated time so it never drifts to a limit.
    With ``paced_hz`` each period starts on a ``RealTimeClock`` deadline, as the
    loop's ticks do: on this kind of machine a thread that sleeps between short
    bursts of work runs each burst several times slower than back to back (the
    core idles and its caches go cold), so only a floor paced like the loop
    measures what the loop itself adds.
    """
    out: list[int] = []
    twin.reset("cylinder", "far")
    clock = RealTimeClock() if paced_hz else None
    start = clock.now() if clock else 0.0
    for i in range(steps):
        if clock is not None and paced_hz:
            clock.sleep_until(start + i / paced_hz)
        if twin.time >= 2.0:
            twin.reset("cylinder", "far")
        phase = 2.0 * math.pi * twin.time / 2.0
        v = np.array((0.05 * math.cos(phase), 0.05 * math.sin(phase), 0.02))
        t0 = time.perf_counter_ns()
        for _ in range(substeps):
            twin.ik_step(v)
            twin.physics_step()
        out.append(time.perf_counter_ns() - t0)
    return out


def steal_time_s() -> float | None:
    """CPU time the hypervisor has taken from this virtual machine since boot (s, all CPUs).

    The ``steal`` column of ``/proc/stat`` (Linux; in USER_HZ ticks of 10 ms);
    None where there is no such file.
    """
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
    except OSError:
        return None
    if len(fields) < 9 or fields[0] != "cpu":
        return None
    return int(fields[8]) / os.sysconf("SC_CLK_TCK")


def bench_loop(
    seconds: float = 60.0,
    rate_hz: float = 500.0,
    *,
    seed: int = 0,
    cpu_wakeup_latency_us: int = 0,
) -> dict[str, Any]:
    """Run the real-time loop on the twin for ``seconds``, driven by the scripted participant.

    The participant shuttles between the start pose and the `cylinder`/`far`
    goal, turning its dial now and then, never grasping, so the arm keeps
    moving for the whole run. As in ``soalab serve``, the thread runs under
    SCHED_FIFO and a CPU wake-up latency limit of ``cpu_wakeup_latency_us`` is
    held throughout, floors included (-1: no request).
    """
    with hold_cpu_wakeup_latency(cpu_wakeup_latency_us) as latency:
        return _bench_loop(seconds, rate_hz, seed, latency=latency)


def _bench_loop(
    seconds: float, rate_hz: float, seed: int, *, latency: CpuWakeupLatency | None
) -> dict[str, Any]:
    robot = ProfiledTwinRobot(control_rate_hz=rate_hz)
    robot.connect()
    robot.reset("cylinder", "far")
    substeps = round(1.0 / (rate_hz * robot.timestep_s))
    floor_twin = Twin(timestep=robot.timestep_s)
    hot_ns = measure_floor_ns(floor_twin, 2000, substeps)
    floor_ns = measure_floor_ns(floor_twin, 1000, substeps, paced_hz=rate_hz)

    waypoints = [goal_position("cylinder", "far"), np.array(START_TCP_POSITION, dtype=float)]
    profile = ParticipantProfile(
        grasp_distance_m=0.0,  # never presses: the run is about the loop, not the grasp
        dial=DialPolicy(mode="wander", initial_alpha=0.5, changes_per_s=0.5),
    )
    participant = ScriptedParticipant(waypoints[0], seed=seed, profile=profile)
    timings: dict[str, list[int]] = {"read": [], "decide": [], "command": [], "record": []}
    legs = [0]

    loop: ControlLoop

    def on_tick(s: Sample) -> None:
        participant.perceive(s.t, s.p_tcp, s.grasp_phase)
        tm = loop.timing
        timings["read"].append(tm.read_ns)
        timings["decide"].append(tm.decide_ns)
        timings["command"].append(tm.command_ns)
        timings["record"].append(tm.record_ns)
        target = waypoints[legs[0] % 2]
        if float(np.linalg.norm(s.p_tcp - target)) < 0.01:
            legs[0] += 1
            loop.p_goal = participant.p_goal = waypoints[legs[0] % 2]

    recorder = MemoryRecorder()
    loop = ControlLoop(
        robot,
        participant,
        recorder,
        waypoints[0],
        config=LoopConfig(rate_hz=rate_hz),
        clock=RealTimeClock(),
        on_tick=on_tick,
    )
    raise_thread_priority()  # as the service's control thread runs
    steal0 = steal_time_s()
    with GcWatch(warn_after_s=1.0 / rate_hz) as gc_watch:
        stats = loop.run(duration_s=seconds)
    steal1 = steal_time_s()
    floor_ns += measure_floor_ns(floor_twin, 1000, substeps, paced_hz=rate_hz)
    hot_ns += measure_floor_ns(floor_twin, 2000, substeps)
    robot.disconnect()
    figures = _loop_figures(stats, rate_hz, timings, robot, floor_ns, legs[0])
    figures["floor_back_to_back_us"] = {"p50": float(np.percentile(np.asarray(hot_ns) / 1e3, 50))}
    figures["garbage_collections"] = gc_watch.figures()
    figures["cpu_wakeup_latency_us"] = (
        latency.limit_us if latency is not None and latency.active else None
    )
    figures["steal_ms"] = (
        None if steal0 is None or steal1 is None else round((steal1 - steal0) * 1e3, 1)
    )
    return figures


def _loop_figures(
    stats: RunStats,
    rate_hz: float,
    timings: dict[str, list[int]],
    robot: ProfiledTwinRobot,
    floor_ns: list[int],
    legs: int,
) -> dict[str, Any]:
    starts = np.asarray(stats.tick_starts)
    span = float(starts[-1] - starts[0]) if starts.size > 1 else math.nan
    compute_us = np.asarray(stats.compute_ns) / 1e3
    decide_us = np.asarray(timings["decide"]) / 1e3
    read_us = np.asarray(timings["read"]) / 1e3
    record_us = np.asarray(timings["record"]) / 1e3
    ik_us = np.asarray(robot.ik_ns) / 1e3
    physics_us = np.asarray(robot.physics_ns) / 1e3
    floor_p50 = float(np.percentile(np.asarray(floor_ns) / 1e3, 50))
    tick_p50 = float(np.percentile(compute_us, 50))

    def both(values: npt.ArrayLike) -> dict[str, float | None]:
        return percentiles(values, 50, 99)

    timing = stats.timing_figures(1.0 / rate_hz)

    return {
        "rate_hz_target": rate_hz,
        "rate_hz_achieved": (starts.size - 1) / span if starts.size > 1 else math.nan,
        "seconds": span,
        "ticks": stats.ticks,
        "missed_ticks": stats.missed_ticks,
        # Why: the loop's own thread was busy, or it was held off the CPU (see RunStats).
        "missed_ticks_busy": stats.missed_ticks_busy,
        "missed_ticks_waiting": stats.missed_ticks_waiting,
        "period_jitter_ms": timing["period_jitter_ms"],
        "lateness_ms": timing["lateness_ms"],
        "tick_compute_us": {
            **timing["tick_compute_us"],
            "split": {
                "physics": both(physics_us),
                "ik": both(ik_us),
                "arbitration_and_limits": both(decide_us),
                "recording": both(record_us),
                "input_and_state_read": both(read_us),
            },
        },
        # Bare IK + physics, paced on the same clock as the loop (see measure_floor_ns).
        "floor_us": {"p50": floor_p50},
        "compute_ratio_to_floor": tick_p50 / floor_p50,
        "participant_legs": legs,
    }


def bench_sim(
    *, task: str = "cylinder", goal: str = "far", seed: int = 0, alpha: float | None = None
) -> dict[str, Any]:
    """Run one scripted trial as fast as possible and compare simulated with wall time."""
    robot = TwinRobot()
    robot.connect()
    profile = ParticipantProfile(dial=DialPolicy(mode="wander", initial_alpha=0.5))
    config = LoopConfig(rate_hz=robot.control_rate_hz, alpha_fixed=alpha)
    wall0 = time.perf_counter()
    result = run_scripted_trial(robot, task, goal, seed=seed, profile=profile, config=config)
    wall = time.perf_counter() - wall0
    robot.disconnect()
    simulated = result.duration_s + 1.0 / robot.control_rate_hz
    return {
        "task": task,
        "goal": goal,
        "seed": seed,
        "ticks": result.stats.ticks,
        "simulated_s": simulated,
        "wall_s": wall,
        "realtime_factor": simulated / wall,
        "wall_us_per_tick": wall / max(result.stats.ticks, 1) * 1e6,
        "grasp_succeeded": result.grasp_succeeded,
        "path_length_m": result.path_length_m,
        "alpha_changes": result.participant.alpha_changes,
    }


def human_report(title: str, figures: dict[str, Any], emit: Callable[[str], None]) -> None:
    """Write ``figures`` as indented ``key: value`` lines under ``title``."""
    emit(title)

    def walk(d: dict[str, Any], indent: int) -> None:
        for key, value in d.items():
            if isinstance(value, dict):
                emit(f"{' ' * indent}{key}:")
                walk(value, indent + 2)
            elif isinstance(value, float):
                emit(f"{' ' * indent}{key}: {value:.4g}")
            else:
                emit(f"{' ' * indent}{key}: {value}")

    walk(figures, 2)
