"""Fixtures for the MuJoCo twin's tests (real MuJoCo, real Menagerie models, no mocks)."""

from __future__ import annotations

import pytest

from sim.twin import Twin


@pytest.fixture
def twin() -> Twin:
    """A fresh twin (the compiled models are cached per process, so this is cheap)."""
    return Twin()
