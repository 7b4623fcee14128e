"""``soalab bench analyze``: the analysis of a synthetic study, its time and peak memory.

A synthetic study (``backend.analysis.synthetic``: 24 participants, 744 trials
by default) is stored in a fresh SQLite database and exported as the lab
exports (every file; samples.csv holds only its header, as the analysis never
reads it). Then ``soalab analyze --export ... --json`` runs ``repeat`` times as
its own process, as a researcher runs it: the wall time of each run (imports
included) and its peak resident memory (``wait4``'s ``ru_maxrss``) are
reported as the median and the worst, with its CPU time (user + system: on a
host shared with other work the wall time is mostly waiting) and the host's
load average. Targets: ≤ 10 s and ≤ 500 MB.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

TARGET_S: Final = 10.0
TARGET_MB: Final = 500.0


def _run_analyze(export: Path, out: Path) -> tuple[float, float, float, dict[str, Any]]:
    """(wall s, CPU s, peak RSS MB, results) of one ``soalab analyze`` process."""
    cmd = [sys.executable, "-m", "backend.cli", "analyze", "--export", str(export)]
    cmd += ["--out", str(out), "--json"]
    with tempfile.TemporaryFile() as stdout, tempfile.TemporaryFile() as stderr:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=stdout, stderr=stderr)
        # Reaped here rather than by Popen.wait: wait4 gives the child's own peak RSS.
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        stdout.seek(0)
        stderr.seek(0)
        if proc.returncode != 0:
            raise RuntimeError(
                f"soalab analyze failed ({proc.returncode}): {stderr.read().decode()[-2000:]}"
            )
        results = json.loads(stdout.read().decode().strip().splitlines()[-1])
    cpu = usage.ru_utime + usage.ru_stime
    return wall, cpu, usage.ru_maxrss / 1024, results  # ru_maxrss: kB on Linux


def bench_analyze(
    participants: int = 24,
    *,
    repeat: int = 3,
    keep: Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Build, export and analyse a synthetic study; the figures (see the module docstring)."""
    from backend.analysis.synthetic import build_synthetic_study  # noqa: PLC0415
    from backend.export.csv import export_study  # noqa: PLC0415
    from backend.storage.db import make_engine, upgrade  # noqa: PLC0415

    say = progress or (lambda _: None)
    with tempfile.TemporaryDirectory(prefix="soalab-bench-analyze-") as tmp:
        root = keep or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        db = root / "synthetic.db"
        if db.exists():
            db.unlink()
        engine = make_engine(f"sqlite:///{db}")
        try:
            upgrade(engine)
            t0 = time.perf_counter()
            study = build_synthetic_study(engine, participants)
            say(
                f"synthetic study: {study.participants} participants, {study.trials} trials "
                f"({time.perf_counter() - t0:.1f} s)"
            )
            export = root / "export"
            rows = export_study(engine, export).rows
            say(f"exported: {rows['trials.csv']} trials, {rows['survey_responses.csv']} answers")
        finally:
            engine.dispose()
        walls, cpus, peaks = [], [], []
        results: dict[str, Any] = {}
        for i in range(repeat):
            wall, cpu, peak_mb, results = _run_analyze(export, root / "report")
            walls.append(wall)
            cpus.append(cpu)
            peaks.append(peak_mb)
            say(f"run {i + 1}/{repeat}: {wall:.2f} s ({cpu:.2f} s CPU), peak RSS {peak_mb:.0f} MB")
    return {
        "participants": study.participants,
        "trials": rows["trials.csv"],
        "answers": rows["survey_responses.csv"],
        "runs": repeat,
        "wall_s_median": statistics.median(walls),
        "wall_s_max": max(walls),
        "cpu_s_median": statistics.median(cpus),
        "cpu_s_max": max(cpus),
        "load_avg_1min": os.getloadavg()[0],
        "peak_rss_mb_median": statistics.median(peaks),
        "peak_rss_mb_max": max(peaks),
        "target_wall_s": TARGET_S,
        "target_rss_mb": TARGET_MB,
        "within_targets": max(walls) <= TARGET_S and max(peaks) <= TARGET_MB,
        "participants_analysed": results.get("participants"),
    }
