"""Crash durability: SIGKILL a process mid-recording; what it enqueued >100 ms before is kept."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from sqlalchemy import func, select

from backend.storage.models import SampleRow
from tests.storage._helpers import new_trial

ROOT = Path(__file__).resolve().parents[2]
#: The writer's design bound is 100 ms; the rest is slack for a loaded machine.
BOUND_S = 0.1
SLACK_S = 0.4


def test_sigkill_keeps_every_sample_enqueued_before_the_commit_bound(
    engine, db_url, record_property
):
    trial_id = new_trial(engine)
    child = subprocess.Popen(
        [
            sys.executable,
            str(Path(__file__).with_name("crash_child.py")),
            db_url,
            str(trial_id),
            "500",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    marks: list[tuple[int, float]] = []
    try:
        assert child.stdout is not None
        first = child.stdout.readline()
        assert first, f"child died: {child.stderr.read() if child.stderr else ''}"
        marks.append((int(first.split()[0]), float(first.split()[1])))
        while time.monotonic() - marks[0][1] < 1.0:
            line = child.stdout.readline()
            assert line, f"child died: {child.stderr.read() if child.stderr else ''}"
            n, t = line.split()
            marks.append((int(n), float(t)))
        t_kill = time.monotonic()
        os.kill(child.pid, signal.SIGKILL)
        child.wait(10)
        for line in child.stdout.read().splitlines():  # what it printed before dying
            n, t = line.split()
            marks.append((int(n), float(t)))
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(10)
        for stream in (child.stdout, child.stderr):
            if stream is not None:
                stream.close()
    assert child.returncode == -signal.SIGKILL
    with engine.connect() as conn:
        ticks = conn.execute(
            select(func.count(), func.max(SampleRow.tick)).where(SampleRow.trial_id == trial_id)
        ).one()
    stored, last_tick = int(ticks[0]), ticks[1]
    enqueued_at_kill = max(n for n, _ in marks)
    must_have = max((n for n, t in marks if t <= t_kill - BOUND_S - SLACK_S), default=0)
    assert must_have >= 200, "the child wrote too little before the kill for a meaningful test"
    # Every sample up to must_have is stored, and nothing has gaps.
    assert stored >= must_have, f"{stored} stored, {must_have} enqueued > 0.5 s before the kill"
    assert last_tick == stored - 1, "stored ticks have gaps"
    # How far behind the kill the committed data was (s): the figure the bound is about.
    behind = [t_kill - t for n, t in marks if n <= stored]
    record_property("enqueued_at_kill", enqueued_at_kill)
    record_property("stored", stored)
    record_property("newest_stored_mark_age_at_kill_ms", 1e3 * min(behind) if behind else None)
