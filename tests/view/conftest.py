"""Fixtures for the 3D view's tests: a real twin and real viser servers on free ports."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest

from backend.view.displays import ExperimenterDisplay, ParticipantDisplay
from sim.twin import Twin

from ._helpers import HOST


@pytest.fixture
def twin() -> Twin:
    """A twin on the cylinder task, far goal (the compiled models are cached per process)."""
    t = Twin()
    t.reset("cylinder", "far")
    return t


@pytest.fixture
def participant(twin: Twin) -> Iterator[ParticipantDisplay]:
    """A participant display on a free port, stopped after the test."""
    display = ParticipantDisplay(twin.model, host=HOST, port=0)
    yield display
    display.stop()


@pytest.fixture
def experimenter(twin: Twin) -> Iterator[ExperimenterDisplay]:
    """An experimenter display on a free port, stopped after the test."""
    display = ExperimenterDisplay(twin.model, host=HOST, port=0)
    yield display
    display.stop()


@pytest.fixture(autouse=True)
def no_thread_left_behind() -> Iterator[None]:
    """Every test stops the servers, publishers and probes it started."""
    before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 3.0
    while (left := set(threading.enumerate()) - before) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not left, f"threads left running: {sorted(t.name for t in left)}"
