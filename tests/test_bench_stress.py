"""The stress bench's own parts: the wake-up baseline and the side-by-side report."""

from __future__ import annotations

import sys
import threading
import time

from backend.bench_server import side_by_side
from backend.bench_stress import wakeup_probe


def test_wakeup_probe_counts_the_deadlines_a_held_thread_could_not_wake_for() -> None:
    quiet = wakeup_probe(0.3)
    assert quiet["wakeups"] + quiet["missed_wakeups"] >= 150  # every deadline: one or the other

    # Another thread takes the GIL for ~200 ms at a time: the probe wakes up late.
    result: dict[str, object] = {}
    old = sys.getswitchinterval()
    sys.setswitchinterval(0.2)
    try:
        probe = threading.Thread(target=lambda: result.update(wakeup_probe(1.0)))
        probe.start()
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            pass
        probe.join()
    finally:
        sys.setswitchinterval(old)
    assert result["missed_wakeups"] > quiet["missed_wakeups"] + 50  # type: ignore[operator]
    assert result["wakeups"] + result["missed_wakeups"] in range(495, 506)  # type: ignore[operator]


def test_side_by_side_writes_one_line_per_figure_with_both_runs() -> None:
    lines: list[str] = []
    side_by_side(
        {
            "unstressed": {"loop": {"missed": 0, "jitter": 0.25}},
            "stressed": {"loop": {"missed": 917, "jitter": 1835.0}, "stress": {"bodies": 3}},
        },
        lines.append,
    )
    rows = {line.split()[0]: line.split()[1:] for line in lines[2:]}
    assert rows["loop.missed"] == ["0", "917"]
    assert rows["loop.jitter"] == ["0.25", "1835"]
    assert rows["stress.bodies"] == ["3"]
