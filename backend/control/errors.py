"""The control service's refusals: what it cannot do now, and why."""

from __future__ import annotations


class ServiceError(RuntimeError):
    """A request the service cannot carry out now; the message says why and what to do."""


class DialNotAtStartError(ServiceError):
    """An absolute dial is not at the trial's initial alpha; bring it there, or override."""
