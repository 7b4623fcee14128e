"""Exceptions raised by the MuJoCo twin (``sim`` package)."""

from __future__ import annotations


class SimError(Exception):
    """Base class of every error the twin raises on purpose."""


class ModelUnavailableError(SimError):
    """The Menagerie robot models could not be found; the message says how to fix it."""


class UnknownTaskError(SimError, KeyError):
    """A task or goal name is not known; the message lists the known ones."""

    def __str__(self) -> str:
        # KeyError.__str__ would repr() the message and wrap it in quotes.
        return str(self.args[0]) if self.args else ""
