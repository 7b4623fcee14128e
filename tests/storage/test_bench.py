"""The storage benchmarks run end to end on tiny sizes and report sane figures."""

from __future__ import annotations

import sqlite3

import numpy as np

from backend.export.bench import bench_export
from backend.storage.bench import bench_writer, make_sample_db


def test_make_sample_db_builds_realistic_rows(tmp_path):
    make_sample_db(tmp_path / "g.db", 40_000)
    with sqlite3.connect(tmp_path / "g.db") as con:
        n, trials, nulls, ages = con.execute(
            "SELECT count(*), count(DISTINCT trial_id), sum(theta_d IS NULL), "
            "sum(input_age IS NULL) FROM samples"
        ).fetchone()
        orphans = con.execute(
            "SELECT count(*) FROM samples WHERE trial_id NOT IN (SELECT id FROM trials)"
        ).fetchone()[0]
    assert (n, trials, orphans) == (40_000, 3, 0)
    assert 0.05 * n < nulls < 0.15 * n and ages == 30


def test_recorded_sample_db_looks_like_the_twins_trials(tmp_path):
    # What the Parquet bench measures on: smooth 500 Hz TCP paths, alpha mostly
    # constant, the flags mostly false, and distinct trials (no codec sees a copy
    # within a row group).
    make_sample_db(tmp_path / "r.db", 60_000, recorded=True)
    with sqlite3.connect(tmp_path / "r.db") as con:
        rows = con.execute(
            "SELECT trial_id, t, p_tcp_x, p_tcp_y, p_tcp_z, alpha, stale_input, speed_limited, "
            "estop, grasp_button FROM samples ORDER BY trial_id, tick"
        ).fetchall()
    a = np.array([r[:6] for r in rows], dtype=float)
    flags = np.array([r[6:] for r in rows], dtype=bool)
    assert len(rows) == 60_000
    trials = np.unique(a[:, 0])
    assert len(trials) == 4
    first = [a[a[:, 0] == trial] for trial in trials]
    assert all(len(f) == 15_000 for f in first)
    # smooth: no TCP step between ticks above 0.1 m/s * 2 ms (plus margin)
    for f in first:
        step = np.linalg.norm(np.diff(f[:, 2:5], axis=0), axis=1)
        assert step.max() < 1e-3
        # alpha constant but for a few dial steps
        assert np.count_nonzero(np.diff(f[:, 5])) <= 2
    assert not np.array_equal(first[0][:, 2:5], first[1][:, 2:5]), "trials are copies"
    assert flags.mean() < 0.01


def test_bench_export_compares_with_the_sqlite_cli(tmp_path):
    lines = []
    figures = bench_export(20_000, workdir=tmp_path, progress=lines.append)
    assert figures["rows"] == 20_000
    assert figures["cli_s"] > 0 and figures["ours_s"] > 0
    assert figures["ratio"] == figures["cli_s"] / figures["ours_s"]
    assert figures["peak_rss_mb"] > 0 and figures["out_mb"] > 0
    assert any("sqlite3 CLI" in m for m in lines)
    assert not list(tmp_path.iterdir()), "the benchmark left files behind"


def test_bench_writer_reports_rates_and_lags():
    lines = []
    figures = bench_writer(seconds=0.4, rate_hz=500.0, progress=lines.append)
    rt = figures["realtime"]
    assert rt["samples"] == 200 + 2000  # the timed ones, then the back-to-back burst
    assert rt["events"] == 2 and rt["failed_attempts"] == 0
    assert rt["commit_lag_ms"]["p50"] > 0 and rt["append_us"]["max"] > 0
    flat = figures["flat_out"]
    assert flat["samples"] > 200 and flat["samples_per_s"] > 0
    assert flat["x_rate_hz"] == flat["samples_per_s"] / 500.0
    split = figures["per_sample_us"]
    assert split["samples"] == 800 and split["flatten"] > 0 and split["insert"] > 0
    assert lines
