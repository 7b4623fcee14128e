"""Where the control loop puts each tick's sample.

The loop only ever calls ``append``, which must return at once: a recorder
never makes the control thread wait on storage. ``MemoryRecorder`` keeps the
samples in a list (tests, benchmarks, simulations); a database-backed
recorder hands them to a writer thread.
"""

from __future__ import annotations

from typing import Protocol

from backend.control.sample import Sample


class Recorder(Protocol):
    """Receives one sample per control tick, in tick order."""

    def append(self, sample: Sample) -> None:
        """Take ``sample``; must not block."""
        ...


class MemoryRecorder:
    """Keeps every sample in memory, in order."""

    def __init__(self) -> None:
        self.samples: list[Sample] = []

    def append(self, sample: Sample) -> None:
        """Keep ``sample``."""
        self.samples.append(sample)

    def __len__(self) -> int:
        return len(self.samples)


class NullRecorder:
    """Drops every sample (for measuring what recording costs)."""

    def append(self, sample: Sample) -> None:
        """Drop ``sample``."""
