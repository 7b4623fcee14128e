"""One trial driven by the scripted participant: the harness tests and simulations share."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from backend.control.loop import Clock, ControlLoop, LoopConfig, RunStats, SimulatedClock
from backend.inputs.scripted import ParticipantProfile, ScriptedParticipant
from backend.robots.base import Robot
from backend.storage.recorder import MemoryRecorder
from sim.tasks import goal_position


@dataclass
class TrialResult:
    """What a scripted trial did: every sample, the loop's stats, and the outcome."""

    task: str
    goal: str
    samples: MemoryRecorder
    stats: RunStats
    participant: ScriptedParticipant
    #: True/False once the grasp action finished; None when the trial timed out first.
    grasp_succeeded: bool | None
    #: Simulated (or real) seconds the trial took.
    duration_s: float

    @property
    def path_length_m(self) -> float:
        """Length of the TCP's path over the whole trial (m)."""
        if len(self.samples) < 2:
            return 0.0
        p = np.array([s.p_tcp for s in self.samples.samples])
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def run_scripted_trial(
    robot: Robot,
    task: str,
    goal: str,
    *,
    seed: int,
    config: LoopConfig | None = None,
    profile: ParticipantProfile | None = None,
    clock: Clock | None = None,
    timeout_s: float = 60.0,
    silent_after_s: float | None = None,
    setup: Callable[[ControlLoop], None] | None = None,
) -> TrialResult:
    """Reset ``robot`` to ``task``/``goal`` and let a scripted participant (``seed``) do the trial.

    The trial ends when the grasp action has finished, or after ``timeout_s``
    seconds of loop time. ``clock`` defaults to a simulated one (as fast as
    possible); pass a ``RealTimeClock`` to run in real time. ``setup`` is called
    with the loop before it runs (to choose an assistance: agency cap, goal inference).
    """
    config = config or LoopConfig(rate_hz=robot.control_rate_hz)
    robot.reset(task, goal)
    p_goal = goal_position(task, goal)
    participant = ScriptedParticipant(
        p_goal, seed=seed, profile=profile, silent_after_s=silent_after_s
    )
    participant.perceive(0.0, robot.read_state().p_tcp)
    recorder = MemoryRecorder()
    loop = ControlLoop(
        robot,
        participant,
        recorder,
        p_goal,
        config=config,
        clock=clock or SimulatedClock(),
        on_tick=lambda s: participant.perceive(s.t, s.p_tcp, s.grasp_phase),
    )
    if setup is not None:
        setup(loop)
    stats = loop.run(duration_s=timeout_s, until=lambda s: s.grasp_phase in _FINISHED)
    final = robot.read_state()
    starts = stats.tick_starts  # each sample's t is its tick's start
    duration = starts[-1] - starts[0] if starts else 0.0
    return TrialResult(
        task=task,
        goal=goal,
        samples=recorder,
        stats=stats,
        participant=participant,
        grasp_succeeded=final.grasp_succeeded if final.grasp_phase.finished else None,
        duration_s=duration,
    )


_FINISHED = frozenset({"succeeded", "failed"})
