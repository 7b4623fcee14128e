"""The adversarial limits bench: the real loop and twin against ``AdversarialInput``.

The run is cut into chunks of ``CHUNK_TICKS`` ticks, each with its own seed
drawn from ``seed`` (so the figures depend on ``ticks`` and ``seed`` only, not
on how many worker processes share the chunks). In a chunk, episodes follow
one another: the twin is reset to a task and goal drawn at random, the loop
(dial alpha, the study's limits) runs 5 to 30 s of simulated time on a
``SimulatedClock`` with the adversarial source, and ``EnvelopeMonitor``
measures every tick from the arm's reported motion. A violation's label names
its chunk: ``run_chunk(*chunk_jobs(ticks, seed)[i])`` runs chunk ``i`` again.
"""

from __future__ import annotations

import logging
import multiprocessing
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from backend.control.loop import ControlLoop, LoopConfig, SimulatedClock
from backend.control.monitor import EnvelopeBounds, EnvelopeMonitor, merge_figures
from backend.control.sample import Sample
from backend.inputs.adversarial import SEGMENT_KINDS, AdversarialInput
from backend.robots.twin import TwinRobot
from backend.storage.recorder import NullRecorder
from sim.tasks import TASK_NAMES, goal_names, goal_position

#: Ticks per chunk (50 s simulated at 500 Hz): the unit of work and of the progress line.
CHUNK_TICKS = 25_000
#: Length of one episode (simulated s), drawn uniformly.
EPISODE_S = (5.0, 30.0)

_robot: TwinRobot | None = None  # one twin per process: compiling the models takes a second


def _twin() -> TwinRobot:
    global _robot  # noqa: PLW0603 - the per-process cache
    if _robot is None:
        _robot = TwinRobot()
        _robot.connect()
    return _robot


def run_chunk(ticks: int, seed: int, chunk: int = 0) -> dict[str, Any]:
    """Run ``ticks`` adversarial ticks with ``seed``; the monitor's figures plus counts.

    Violations are labelled ``chunk <chunk> <task>/<goal>`` with the chunk's loop time:
    ``run_chunk`` with the same arguments reproduces one.
    """
    robot = _twin()
    config = LoopConfig(rate_hz=robot.control_rate_hz)
    rng = np.random.default_rng(seed)
    source = AdversarialInput(int(rng.integers(2**31)), period_s=config.period_s)
    monitor = EnvelopeMonitor(config)

    def on_tick(s: Sample) -> None:
        monitor.observe(s, source.segment)

    clock = SimulatedClock()
    loop = ControlLoop(
        robot,
        source,
        NullRecorder(),
        goal_position(TASK_NAMES[0], goal_names(TASK_NAMES[0])[0]),
        config=config,
        clock=clock,
        on_tick=on_tick,
    )
    wall0 = time.perf_counter()
    # The loop warns at each run of refused inputs, hundreds of times here: counted instead.
    loop_log = logging.getLogger("backend.control.loop")
    level = loop_log.level
    loop_log.setLevel(logging.ERROR)
    try:
        episodes = _episodes(robot, loop, monitor, rng, ticks, chunk)
    finally:
        loop_log.setLevel(level)
    figures = monitor.figures()
    figures["episodes"] = episodes
    figures["segments"] = dict(source.counts)
    figures["refused_input_episodes"] = loop.refused_episodes
    figures["wall_s"] = time.perf_counter() - wall0
    figures["chunk"] = chunk
    return figures


def _episodes(
    robot: TwinRobot,
    loop: ControlLoop,
    monitor: EnvelopeMonitor,
    rng: np.random.Generator,
    ticks: int,
    chunk: int,
) -> int:
    """Run episodes on random tasks and goals for ``ticks`` ticks; returns how many."""
    config = loop.config
    clock = loop.clock
    done = episodes = 0
    while done < ticks:
        task = TASK_NAMES[int(rng.integers(len(TASK_NAMES)))]
        goals = goal_names(task)
        goal = goals[int(rng.integers(len(goals)))]
        robot.reset(task, goal)
        loop.p_goal = goal_position(task, goal)
        monitor.start_episode(f"chunk {chunk} {task}/{goal}")
        n = min(ticks - done, round(float(rng.uniform(*EPISODE_S)) * config.rate_hz))
        clock.sleep_until(clock.now() + config.period_s)  # episodes never share a tick time
        done += loop.run(max_ticks=n).ticks
        episodes += 1
    return episodes


def chunk_jobs(ticks: int, seed: int) -> list[tuple[int, int, int]]:
    """The run's chunks as ``run_chunk`` arguments: (ticks, seed, index), in order."""
    sizes = [CHUNK_TICKS] * (ticks // CHUNK_TICKS)
    if ticks % CHUNK_TICKS:
        sizes.append(ticks % CHUNK_TICKS)
    seeds = [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(seed).spawn(len(sizes))]
    return [(n, s, i) for i, (n, s) in enumerate(zip(sizes, seeds, strict=True))]


def _run_chunk_args(args: tuple[int, int, int]) -> dict[str, Any]:
    return run_chunk(*args)


def bench_limits(
    ticks: int,
    *,
    seed: int = 0,
    workers: int = 1,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run ``ticks`` adversarial ticks (see the module docstring) and return the figures.

    The first keys are the ones the issue asks for: ``ticks``,
    ``max_tcp_speed_m_s``, ``max_box_excursion_mm``, ``max_stale_to_stop_ms``,
    ``violations``; then the counts per kind and the bounds they were judged by.
    """
    if ticks < 1 or workers < 1:
        raise ValueError(f"ticks and workers must be >= 1, got {ticks}, {workers}")
    jobs = chunk_jobs(ticks, seed)
    parts: list[dict[str, Any]] = []
    wall0 = time.perf_counter()

    def report(part: dict[str, Any]) -> None:
        parts.append(part)
        if progress is None:
            return
        merged = merge_figures(parts)
        progress(
            f"limits: {merged['ticks']}/{ticks} ticks "
            f"({time.perf_counter() - wall0:.0f} s): "
            f"max speed {merged['max_tcp_speed_m_s']:.4f} m/s, "
            f"max excursion {merged['max_box_excursion_mm']:.2f} mm, "
            f"max stale stop {merged['max_stale_to_stop_ms']:.1f} ms, "
            f"violations {merged['violations']}"
        )

    if workers == 1 or len(jobs) == 1:
        for job in jobs:
            report(run_chunk(*job))
    else:
        # spawn, not fork: MuJoCo and the logging threads of the parent do not survive fork.
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(min(workers, len(jobs))) as pool:
            for part in pool.imap_unordered(_run_chunk_args, jobs):
                report(part)
    wall = time.perf_counter() - wall0
    parts.sort(key=lambda p: p["chunk"])  # in chunk order, however the workers finished
    figures = merge_figures(parts)
    figures["simulated_s"] = figures["ticks"] * LoopConfig().period_s
    figures["wall_s"] = wall
    figures["episodes"] = sum(p["episodes"] for p in parts)
    figures["refused_input_episodes"] = sum(p["refused_input_episodes"] for p in parts)
    figures["segments"] = {k: sum(p["segments"][k] for p in parts) for k in SEGMENT_KINDS}
    cfg, bounds = LoopConfig(), EnvelopeBounds()
    figures["bounds"] = {
        "tcp_speed_m_s": bounds.speed_factor * cfg.v_max,
        "box_excursion_mm": bounds.box_tolerance_m * 1e3,
        "stale_to_stop_ms": (cfg.input_timeout_s + cfg.period_s) * 1e3,
    }
    figures["seed"] = seed
    figures["workers"] = workers
    return figures
