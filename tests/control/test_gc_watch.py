"""Garbage collections are timed per generation and the long ones are named in the log."""

from __future__ import annotations

import gc
import logging

from backend.control.gc_watch import GcWatch


def test_collections_are_counted_per_generation_while_installed(caplog):
    with caplog.at_level(logging.WARNING), GcWatch(warn_after_s=0.0) as watch:
        gc.collect(2)
        gc.collect(0)
    figures = watch.figures()
    assert figures["gen2"]["count"] >= 1
    assert figures["gen0"]["count"] >= 1
    assert figures["gen2"]["max_ms"] > 0
    assert figures["gen2"]["total_ms"] >= figures["gen2"]["max_ms"]
    assert "garbage collection of generation 2" in caplog.text
    assert "MainThread" in caplog.text
    after = figures["gen2"]["count"]
    gc.collect(2)  # uninstalled: no longer counted
    assert watch.figures()["gen2"]["count"] == after
    assert watch._callback not in gc.callbacks


def test_short_collections_are_not_logged(caplog):
    with caplog.at_level(logging.WARNING), GcWatch(warn_after_s=10.0):
        gc.collect(0)
    assert "garbage collection" not in caplog.text
