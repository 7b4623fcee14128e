"""The control benchmarks' output: the figures they promise, as the last line of JSON.

They run as the command line runs them, in a process of their own (bench loop
raises its thread to real-time priority). Nothing here judges the times.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


def _bench(*args: str) -> tuple[str, dict]:
    done = subprocess.run(
        [sys.executable, "-m", "backend.cli", "bench", *args, "--json"],
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    )
    lines = done.stdout.strip().splitlines()
    return done.stdout, json.loads(lines[-1])


def test_bench_loop_prints_every_figure_it_promises():
    out, figures = _bench("loop", "--seconds", "1")
    assert "running the 500 Hz real-time loop" in out
    assert figures["rate_hz_target"] == 500.0
    assert figures["ticks"] + figures["missed_ticks"] == 500  # each deadline of 1 s, once
    assert figures["missed_ticks"] == figures["missed_ticks_busy"] + figures["missed_ticks_waiting"]
    assert set(figures["period_jitter_ms"]) == {"p50", "p99", "max"}
    compute = figures["tick_compute_us"]
    assert {"p50", "p99"} <= set(compute)
    assert set(compute["split"]) >= {"physics", "ik", "arbitration_and_limits", "recording"}
    assert figures["floor_us"]["p50"] > 0
    ratio = compute["p50"] / figures["floor_us"]["p50"]
    assert abs(figures["compute_ratio_to_floor"] - ratio) < 1e-9
    assert figures["floor_back_to_back_us"]["p50"] > 0


def test_bench_sim_prints_the_real_time_factor():
    _, figures = _bench("sim")
    assert figures["realtime_factor"] == figures["simulated_s"] / figures["wall_s"]
    assert figures["grasp_succeeded"] is True


def test_bench_limits_prints_the_envelope_figures_and_a_progress_line():
    out, figures = _bench("limits", "--ticks", "3000", "--seed", "2")
    assert "limits: 3000/3000 ticks" in out  # the progress line
    assert figures["ticks"] == 3000
    for key in ("max_tcp_speed_m_s", "max_box_excursion_mm", "max_stale_to_stop_ms"):
        assert isinstance(figures[key], float) and figures[key] >= 0.0, key
    assert figures["max_tcp_speed_m_s"] > 0.0  # the arm moved, and was measured moving
    kinds = figures["violations_by_kind"]
    assert set(kinds) == {"speed", "box", "stale_stop", "stale_command", "stale_brake", "grasp_box"}
    assert figures["violations"] == sum(kinds.values())
    assert figures["bounds"] == {
        "tcp_speed_m_s": pytest.approx(0.105),
        "box_excursion_mm": 1.0,
        "stale_to_stop_ms": pytest.approx(102.0),
    }
    assert sum(figures["segments"].values()) > 0
    assert figures["simulated_s"] == pytest.approx(6.0)
