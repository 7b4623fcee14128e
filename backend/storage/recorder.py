"""Where the control loop puts each tick's sample.

The loop only ever calls ``append``, which must return at once: a recorder
never makes the control thread wait on storage. ``MemoryRecorder`` keeps the
samples in a list (tests, benchmarks, simulations); a database-backed
recorder hands them to a writer thread.
"""

from __future__ import annotations

import dataclasses
import operator
from typing import Any, Protocol

from backend.control.sample import Sample


class Recorder(Protocol):
    """Receives one sample per control tick, in tick order."""

    def append(self, sample: Sample) -> None:
        """Take ``sample``; must not block."""
        ...


#: A sample's fields in order: ``Sample(*_as_row(sample))`` rebuilds it.
_as_row = operator.attrgetter(*(f.name for f in dataclasses.fields(Sample)))


class MemoryRecorder:
    """Keeps every sample in memory, in order.

    Each sample is kept as a plain tuple of its fields. A tuple holding only
    numbers, strings and arrays is one the garbage collector stops tracking
    the first time it sees it; a ``Sample`` it would walk in every collection
    of its generation. A minute at 500 Hz is 30,000 samples, and collecting
    them as objects took about 4 ms inside a control tick (two ticks missed).
    ``samples`` rebuilds the ``Sample`` objects when read: new objects equal to
    those appended (sharing their arrays), in a list the recorder keeps, so
    read it, do not change it. One thread appends and reads.
    """

    def __init__(self) -> None:
        self._rows: list[tuple[Any, ...]] = []
        self._samples: list[Sample] = []

    def append(self, sample: Sample) -> None:
        """Keep ``sample``."""
        self._rows.append(_as_row(sample))

    @property
    def samples(self) -> list[Sample]:
        """Every sample so far, in order (rebuilt from the rows kept since the last read)."""
        built = self._samples
        if len(built) < len(self._rows):
            built.extend(Sample(*row) for row in self._rows[len(built) :])
        return built

    def __len__(self) -> int:
        return len(self._rows)


class NullRecorder:
    """Drops every sample (for measuring what recording costs)."""

    def append(self, sample: Sample) -> None:
        """Drop ``sample``."""
