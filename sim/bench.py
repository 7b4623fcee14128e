"""Per-step cost of the twin: ``python -m sim.bench [--steps N]``.

Times ``Twin.ik_step`` and ``Twin.physics_step`` separately (``time.perf_counter_ns``)
while the TCP drives from the start pose towards the ``cylinder``/``near`` goal at
0.1 m/s (closed loop on position, one timestep per command), then times one whole
scripted trial (drive to the goal, grasp) through ``Twin.step`` and reports its
real-time factor. Results go to the log (stdout when run as a script).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

import numpy as np

from sim import tasks
from sim.twin import Twin

_log = logging.getLogger(__name__)


def _velocity_to(twin: Twin, goal: np.ndarray, speed: float, out: np.ndarray) -> float:
    """TCP velocity towards ``goal`` (m/s, base frame) written to ``out``; returns the distance."""
    err = goal - twin.tcp_position()
    dist = float(np.linalg.norm(err))
    if dist > 1e-9:
        np.multiply(err, min(speed, 4.0 * dist) / dist, out=out)
    else:
        out[:] = 0.0
    return dist


def time_steps(steps: int = 3000) -> dict[str, float]:
    """Median and 90th percentile (us) of ``ik_step`` and ``physics_step`` over ``steps`` steps."""
    twin = Twin()
    twin.reset("cylinder", "near")
    goal = tasks.goal_position("cylinder", "near")
    v = np.zeros(3)
    ik = np.empty(steps)
    physics = np.empty(steps)
    clock = time.perf_counter_ns
    for i in range(steps):
        _velocity_to(twin, goal, 0.1, v)
        t0 = clock()
        twin.ik_step(v)
        t1 = clock()
        twin.physics_step()
        t2 = clock()
        ik[i] = t1 - t0
        physics[i] = t2 - t1
    return {
        "ik_step_median_us": float(np.median(ik)) / 1e3,
        "ik_step_p90_us": float(np.percentile(ik, 90)) / 1e3,
        "physics_step_median_us": float(np.median(physics)) / 1e3,
        "physics_step_p90_us": float(np.percentile(physics, 90)) / 1e3,
    }


def time_trial(task: str = "cylinder", goal: str = "near", dt: float = 0.002) -> dict[str, float]:
    """Wall time of one scripted trial (drive to the goal, grasp) at control period ``dt`` s."""
    twin = Twin()
    twin.reset(task, goal)
    target = tasks.goal_position(task, goal)
    v = np.zeros(3)
    t0 = time.perf_counter()
    while _velocity_to(twin, target, 0.1, v) > 1e-4 and twin.time < 20.0:
        twin.step(v, dt)
    twin.start_grasp()
    while twin.grasp_phase.running:
        twin.step(v, dt)
    wall = time.perf_counter() - t0
    return {
        "trial_sim_s": twin.time,
        "trial_wall_s": wall,
        "real_time_factor": twin.time / wall,
        "grasp_succeeded": float(bool(twin.grasp_succeeded)),
    }


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point: log the step costs and one trial's real-time factor."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="timed steps (default 3000)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stdout)
    for name, value in {**time_steps(args.steps), **time_trial()}.items():
        _log.info("%-24s %10.2f", name, value)


if __name__ == "__main__":
    main()
