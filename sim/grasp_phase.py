"""The phases of the grasp action, shared by the twin and the ``Robot`` interface."""

from __future__ import annotations

import enum


class GraspPhase(enum.StrEnum):
    """Where the grasp action stands: the paper's button press runs approach, close, lift.

    Each member carries two flags: ``running`` (the grasp action is moving the
    arm, so user commands are ignored) and ``finished`` (it has ended with a
    verdict). They are plain attributes, not properties: the control tick reads
    them at 500 Hz, where an enum property costs 0.3 µs a read. A member is the
    ``str`` of its value (what the samples' ``grasp_phase`` column stores).
    """

    IDLE = ("idle", False, False)
    APPROACH = ("approach", True, False)
    CLOSE = ("close", True, False)
    LIFT = ("lift", True, False)
    SUCCEEDED = ("succeeded", False, True)
    FAILED = ("failed", False, True)

    running: bool
    finished: bool

    def __new__(cls, value: str, running: bool, finished: bool) -> GraspPhase:
        member = str.__new__(cls, value)
        member._value_ = value
        member.running = running
        member.finished = finished
        return member
