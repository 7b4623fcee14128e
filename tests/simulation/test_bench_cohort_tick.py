"""``soalab bench cohort-tick``: it runs a simulated participant and prints its figures.

Run as the command line runs it, in a process of its own; nothing here judges the times.
"""

from __future__ import annotations

import json
import subprocess
import sys


def test_bench_cohort_tick_runs_the_trials_asked_for_and_prints_cpu_figures():
    done = subprocess.run(
        [sys.executable, "-m", "backend.cli", "bench", "cohort-tick", "--trials", "1", "--json"],
        capture_output=True,
        text=True,
        check=True,
        timeout=600,
    )
    lines = done.stdout.strip().splitlines()
    assert "one simulated participant, its first 1 trial(s)" in lines[0]
    figures = json.loads(lines[-1])
    assert figures["trials"] == 1
    assert figures["simulated_s"] > 0 and figures["cpu_s"] > 0 and figures["wall_s"] > 0
    per_cpu = figures["simulated_s"] / figures["cpu_s"]
    assert abs(figures["simulated_s_per_cpu_s"] - per_cpu) <= 0.01 * per_cpu + 1e-3
    physics = figures["physics_only_simulated_s_per_cpu_s"]
    assert physics > 0
    assert abs(figures["share_of_physics_only"] - per_cpu / physics) <= 0.01
    by_thread = figures["cpu_s_by_thread"]
    assert set(by_thread) == {
        "control_loop",
        "sample_writer",
        "trial_closing",
        "session_and_study",
        "other",
    }
    assert by_thread["control_loop"] > 0  # the loop ticked the trial
    assert sum(by_thread.values()) <= figures["cpu_s"] + 0.1


def test_bench_cohort_tick_refuses_zero_trials():
    done = subprocess.run(
        [sys.executable, "-m", "backend.cli", "bench", "cohort-tick", "--trials", "0"],
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2
    assert "--trials" in done.stderr
