"""The phases of the grasp action, shared by the twin and the ``Robot`` interface."""

from __future__ import annotations

import enum


class GraspPhase(enum.Enum):
    """Where the grasp action stands: the paper's button press runs approach, close, lift."""

    IDLE = "idle"
    APPROACH = "approach"
    CLOSE = "close"
    LIFT = "lift"
    SUCCEEDED = "succeeded"
    FAILED = "failed"

    @property
    def running(self) -> bool:
        """Whether the grasp action is moving the arm (user commands are ignored)."""
        return self in (GraspPhase.APPROACH, GraspPhase.CLOSE, GraspPhase.LIFT)

    @property
    def finished(self) -> bool:
        """Whether the grasp action has ended with a verdict."""
        return self in (GraspPhase.SUCCEEDED, GraspPhase.FAILED)
