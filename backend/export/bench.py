"""Benchmarks of the export: CSV against the sqlite3 CLI, and Parquet against CSV.

Each returns a plain dict of figures; nothing here asserts on time (absolute
timings on a shared machine are noise). The comparisons that matter are ratios
measured in the same run on the same database (``backend.storage.bench.make_sample_db``).
"""

from __future__ import annotations

import os
import shutil
import sqlite3
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

from backend.export.csv import export_study
from backend.storage.bench import Progress, _drop_file, _RssSampler, _say, make_sample_db
from backend.storage.db import make_engine


def bench_export(
    rows: int = 10_000_000,
    *,
    workdir: str | os.PathLike[str] | None = None,
    db_path: str | os.PathLike[str] | None = None,
    workers: int = 2,
    block_rows: int = 16_384,
    cli: str = "sqlite3",
    repeat: int = 1,
    keep: bool = False,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Export ``rows`` samples with our exporter and with the sqlite3 CLI; figures.

    Builds the database in ``workdir`` (default: a new temporary folder),
    unless ``db_path`` names one already built by ``make_sample_db`` (then
    ``rows`` is read from it). Each of ``repeat`` rounds runs the CLI, then our
    ``export_study``, writing to the same folder and deleting the output after;
    the best time of each is compared. ``ratio`` = cli_s / ours_s (> 1: ours is
    faster). ``peak_rss_mb`` is our process's peak resident memory during our
    export, ``rss_growth_mb`` its growth over the start of the export.
    """
    if shutil.which(cli) is None:
        raise FileNotFoundError(f"the sqlite3 CLI {cli!r} is not on PATH")
    made_dir = workdir is None
    base = Path(tempfile.mkdtemp(prefix="soalab-bench-") if workdir is None else workdir)
    base.mkdir(parents=True, exist_ok=True)
    figures: dict[str, Any] = {}
    try:
        if db_path is None:
            db = base / "bench.db"
            _say(progress, f"generating {rows:,} samples in {db} ...")
            figures["generate_s"] = make_sample_db(db, rows, progress=progress)
        else:
            db = Path(db_path)
            figures["generate_s"] = None
        with sqlite3.connect(db) as con:
            rows = int(con.execute("SELECT count(*) FROM samples").fetchone()[0])
        figures["rows"] = rows
        figures["db_mb"] = db.stat().st_size / 1e6
        with open(db, "rb") as f:  # warm the page cache, so neither side pays for the first read
            while f.read(1 << 24):
                pass
        cli_version = subprocess.run(
            [cli, "--version"], capture_output=True, text=True, check=True
        ).stdout.split()[0]
        # Load the export's libraries now, so the RSS growth measured is the export's buffers.
        import adbc_driver_sqlite.dbapi  # noqa: F401, PLC0415
        import pyarrow.csv  # type: ignore[import-untyped]  # noqa: F401, PLC0415

        cli_times: list[float] = []
        our_times: list[float] = []
        peak = growth = 0.0
        out_dir = base / "export"
        cli_out = base / "cli.csv"
        engine = make_engine(f"sqlite:///{db}")
        try:
            for i in range(repeat):
                _say(progress, f"round {i + 1}/{repeat}: sqlite3 CLI ...")
                t0 = time.perf_counter()
                with open(cli_out, "wb") as f:
                    subprocess.run(
                        [cli, "-csv", "-header", str(db), "select * from samples"],
                        stdout=f,
                        check=True,
                    )
                cli_times.append(time.perf_counter() - t0)
                figures["cli_out_mb"] = cli_out.stat().st_size / 1e6
                _drop_file(cli_out)
                _say(progress, f"  sqlite3 CLI: {cli_times[-1]:.2f} s; ours ...")
                with _RssSampler() as rss:
                    t0 = time.perf_counter()
                    result = export_study(
                        engine, out_dir, workers=workers, block_rows=block_rows, progress=progress
                    )
                    our_times.append(time.perf_counter() - t0)
                peak = max(peak, rss.peak_bytes / 1e6)
                growth = max(growth, (rss.peak_bytes - rss.start_bytes) / 1e6)
                if result.rows["samples.csv"] != rows:
                    raise RuntimeError(
                        f"exported {result.rows['samples.csv']} samples of {rows}"
                    )  # pragma: no cover
                figures["out_mb"] = (out_dir / "samples.csv").stat().st_size / 1e6
                shutil.rmtree(out_dir)
                _say(progress, f"  ours: {our_times[-1]:.2f} s")
        finally:
            engine.dispose()
        ours = min(our_times)
        cli_s = min(cli_times)
        figures.update(
            {
                "cli": f"{cli} {cli_version}",
                "cli_s": cli_s,
                "ours_s": ours,
                "ratio": cli_s / ours,
                "rows_per_s": rows / ours,
                "out_mb_per_s": figures["out_mb"] / ours,
                "peak_rss_mb": peak,
                "rss_growth_mb": growth,
                "workers": workers,
                "block_rows": block_rows,
                "cli_runs_s": cli_times,
                "our_runs_s": our_times,
            }
        )
        return figures
    finally:
        if not keep:
            if made_dir:
                shutil.rmtree(base, ignore_errors=True)
            elif db_path is None:
                for suffix in ("", "-wal", "-shm"):
                    Path(str(base / "bench.db") + suffix).unlink(missing_ok=True)


def bench_export_parquet(
    rows: int = 10_000_000,
    *,
    db_path: str | os.PathLike[str] | None = None,
    workers: int = 2,
    repeat: int = 1,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Export ``rows`` samples as CSV and as Parquet (``export_study_parquet``); figures.

    Builds the database in a temporary folder unless ``db_path`` names one made
    by ``make_sample_db``: samples shaped like the twin's recordings (``recorded=True``:
    smooth TCP paths at 500 Hz, α mostly constant, flags mostly false), because noisy
    random doubles, which no codec compresses, understate Parquet's gain (3.2x smaller
    against 7.4x on recorded rehearsal samples). Each of ``repeat`` rounds writes the
    CSV export, then the Parquet export; the best time of each is compared. ``size_ratio`` =
    samples.csv / samples.parquet bytes (> 1: Parquet is smaller), ``time_ratio``
    = CSV s / Parquet s (> 1: Parquet is faster). ``parquet_peak_rss_mb`` and
    ``parquet_rss_growth_mb`` are this process's resident memory during the
    Parquet export.
    """
    from backend.export.parquet import export_study_parquet  # noqa: PLC0415

    base = Path(tempfile.mkdtemp(prefix="soalab-bench-parquet-"))
    figures: dict[str, Any] = {}
    try:
        if db_path is None:
            db = base / "bench.db"
            _say(progress, f"generating {rows:,} samples in {db} ...")
            figures["generate_s"] = make_sample_db(db, rows, recorded=True, progress=progress)
        else:
            db = Path(db_path)
        with sqlite3.connect(db) as con:
            rows = int(con.execute("SELECT count(*) FROM samples").fetchone()[0])
        figures["rows"] = rows
        with open(db, "rb") as f:  # warm the page cache for both
            while f.read(1 << 24):
                pass
        import adbc_driver_sqlite.dbapi  # noqa: F401, PLC0415
        import pyarrow.parquet  # type: ignore[import-untyped]  # noqa: F401, PLC0415

        csv_times: list[float] = []
        pq_times: list[float] = []
        peak = growth = 0.0
        engine = make_engine(f"sqlite:///{db}")
        try:
            for i in range(repeat):
                out = base / "csv"
                _say(progress, f"round {i + 1}/{repeat}: CSV ...")
                t0 = time.perf_counter()
                export_study(engine, out, workers=workers)
                csv_times.append(time.perf_counter() - t0)
                figures["csv_mb"] = (out / "samples.csv").stat().st_size / 1e6
                shutil.rmtree(out)
                _say(progress, f"  CSV: {csv_times[-1]:.2f} s; Parquet ...")
                out = base / "parquet"
                with _RssSampler() as rss:
                    t0 = time.perf_counter()
                    result = export_study_parquet(engine, out, workers=workers)
                    pq_times.append(time.perf_counter() - t0)
                peak = max(peak, rss.peak_bytes / 1e6)
                growth = max(growth, (rss.peak_bytes - rss.start_bytes) / 1e6)
                if result.rows["samples.parquet"] != rows:  # pragma: no cover
                    raise RuntimeError(f"exported {result.rows['samples.parquet']} of {rows}")
                figures["parquet_mb"] = (out / "samples.parquet").stat().st_size / 1e6
                shutil.rmtree(out)
                _say(progress, f"  Parquet: {pq_times[-1]:.2f} s")
        finally:
            engine.dispose()
        figures.update(
            {
                "csv_s": min(csv_times),
                "parquet_s": min(pq_times),
                "size_ratio": figures["csv_mb"] / figures["parquet_mb"],
                "time_ratio": min(csv_times) / min(pq_times),
                "parquet_peak_rss_mb": peak,
                "parquet_rss_growth_mb": growth,
                "workers": workers,
                "csv_runs_s": csv_times,
                "parquet_runs_s": pq_times,
            }
        )
        return figures
    finally:
        shutil.rmtree(base, ignore_errors=True)


# -- writer ------------------------------------------------------------------------------
