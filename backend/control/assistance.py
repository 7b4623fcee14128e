"""A trial's assistance options beyond the paper: the agency cap and goal inference.

Both are choices a protocol makes per trial, recorded with the trial
(``trials.alpha_cap``, ``theta_max_rad``, ``goal_source``, ``goal_candidates``,
``goal_threshold``) so an analysis knows what ran:

- the *agency cap* (``alpha_cap = agency_cap``): each tick alpha is lowered to the
  largest value keeping the arbitrated command within ``theta_max_rad`` of the
  user's (``backend.control.arbitration.agency_cap_alpha``);
- *goal inference* (``goal_source = inferred``): the robot is not told the goal
  but infers it among ``goal_candidates`` ("task/goal" names, 2 or 3, whose
  objects stand on the table together) from the joystick
  (``backend.control.goal_inference``), assisting only once one passes
  ``goal_threshold``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from backend.control.goal_inference import MAX_GOALS, GoalInferenceConfig
from backend.vocabulary import AlphaCap, GoalSource
from sim.tasks import TASKS, goal_position

FloatArray = npt.NDArray[np.float64]


class AssistanceError(ValueError):
    """An assistance setting that cannot run; the message says which and why."""


def parse_candidate(name: str) -> tuple[str, str]:
    """``"task/goal"`` as ``(task, goal)``, or ``AssistanceError`` naming the known ones."""
    task, sep, goal = str(name).partition("/")
    if not sep or task not in TASKS or goal not in TASKS[task].goals:
        known = ", ".join(f"{t}/{g}" for t in TASKS for g in TASKS[t].goals)
        raise AssistanceError(f"unknown candidate goal {name!r}; known: {known}")
    return task, goal


@dataclass(frozen=True)
class Assistance:
    """What a trial runs beyond Eq. 1; the default is the paper's (no cap, known goal)."""

    alpha_cap: str = AlphaCap.NONE
    #: The agency cap's bound on theta_d (rad, in (0, pi]); None without the cap.
    theta_max_rad: float | None = None
    goal_source: str = GoalSource.KNOWN
    #: Candidate goals as "task/goal" names (2-3, the trial's own among them); () when known.
    goal_candidates: tuple[str, ...] = ()
    #: Posterior the most likely candidate must pass before the robot assists.
    goal_threshold: float = GoalInferenceConfig().threshold

    def __post_init__(self) -> None:
        if self.alpha_cap not in tuple(AlphaCap):
            raise AssistanceError(
                f"alpha_cap must be one of {', '.join(AlphaCap)}, got {self.alpha_cap!r}"
            )
        if self.alpha_cap == AlphaCap.AGENCY_CAP:
            theta = self.theta_max_rad
            if (
                isinstance(theta, bool)
                or not isinstance(theta, (int, float))
                or not (math.isfinite(theta) and 0.0 < theta <= math.pi)
            ):
                raise AssistanceError(
                    f"the agency cap needs theta_max_rad in (0, pi], got {theta!r}"
                )
        elif self.theta_max_rad is not None:
            raise AssistanceError("theta_max_rad is a setting of the agency cap: set alpha_cap")
        if self.goal_source not in tuple(GoalSource):
            raise AssistanceError(
                f"goal_source must be one of {', '.join(GoalSource)}, got {self.goal_source!r}"
            )
        if self.goal_source == GoalSource.INFERRED:
            names = tuple(self.goal_candidates)
            if not 2 <= len(names) <= MAX_GOALS or len(set(names)) != len(names):
                raise AssistanceError(
                    f"goal inference needs 2 to {MAX_GOALS} distinct candidate goals, got "
                    f"{list(names)!r}"
                )
            tasks_seen = [parse_candidate(n)[0] for n in names]
            if len(set(tasks_seen)) != len(tasks_seen):
                raise AssistanceError(
                    "each candidate must be a different object (one placement per task)"
                )
            if not (0.0 < self.goal_threshold < 1.0):
                raise AssistanceError(
                    f"goal_threshold must be in (0, 1), got {self.goal_threshold!r}"
                )
        elif self.goal_candidates:
            raise AssistanceError("goal_candidates are for goal inference: set goal_source")

    @property
    def capped(self) -> bool:
        """The agency cap runs."""
        return self.alpha_cap == AlphaCap.AGENCY_CAP

    @property
    def inferred(self) -> bool:
        """Goal inference runs."""
        return self.goal_source == GoalSource.INFERRED

    def check_trial_goal(self, task: str, goal: str) -> None:
        """With goal inference, the trial's own object must be one of the candidates."""
        if self.inferred and f"{task}/{goal}" not in self.goal_candidates:
            raise AssistanceError(
                f"the trial's goal {task}/{goal} is not among the candidates "
                f"{', '.join(self.goal_candidates)}"
            )

    def candidate_positions(self) -> FloatArray:
        """Pre-grasp TCP positions of the candidates (m, base frame, shape (n, 3))."""
        return np.array([goal_position(*parse_candidate(n)) for n in self.goal_candidates])

    def inference_config(self) -> GoalInferenceConfig:
        """The goal filter's settings for this trial."""
        return GoalInferenceConfig(threshold=self.goal_threshold)

    def columns(self) -> dict[str, Any]:
        """The trial columns that record this assistance.

        ``backend.storage.repository.ASSISTANCE_TRIAL_FIELDS`` names them.
        """
        return {
            "alpha_cap": str(AlphaCap(self.alpha_cap)),
            "theta_max_rad": None if self.theta_max_rad is None else float(self.theta_max_rad),
            "goal_source": str(GoalSource(self.goal_source)),
            "goal_candidates": " ".join(self.goal_candidates) if self.inferred else None,
            "goal_threshold": float(self.goal_threshold) if self.inferred else None,
        }
