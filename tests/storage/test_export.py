"""CSV export: every file, headers, codebook coverage, exact values, flat memory.

The study files (participants, sessions, survey responses, perception) are
checked with a study in ``test_export_study.py``.
"""

from __future__ import annotations

import csv
import datetime as dt
import json
import math
import threading

import numpy as np
import pytest
from sqlalchemy import func, select

from backend.export.codebook import CODEBOOK, CODEBOOK_VERSION, FILE_COLUMNS
from backend.export.csv import export_study, samples_copy_sql
from backend.storage.bench import _RssSampler, make_sample_db
from backend.storage.models import SAMPLE_COLUMNS, Event, SampleRow, Trial
from backend.storage.repository import Repository
from backend.storage.rows import sample_row
from backend.storage.writer import SampleWriter
from tests.storage._helpers import AWKWARD_FLOATS, make_sample, new_trial


def _read(path):
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.reader(f))


def _fill(engine, n_per_trial=(300, 5)):
    """Two trials recorded through the writer (with awkward floats, NaN, inf) and events."""
    rng = np.random.default_rng(3)
    repo = Repository(engine)
    recorded = {}
    with SampleWriter(engine) as writer:
        for k, n in enumerate(n_per_trial):
            trial_id = new_trial(engine, settings={"k": k, "label": 'with "quotes", commas'})
            samples = []
            for i in range(n):
                over = {}
                if i % 3 == 0:
                    over["theta_d"] = math.nan
                if i == 0:
                    over["input_age"] = math.inf
                if i < len(AWKWARD_FLOATS):
                    x = AWKWARD_FLOATS[i]
                    over["q"] = np.array([x, -x, x * 0.5, 1.0, 0.0, -0.0, 2.0])
                samples.append(make_sample(i, rng, **over))
            rec = writer.recorder_for(trial_id)
            for s in samples:
                rec.append(s)
            writer.add_event("trial_start", {"k": k}, trial_id=trial_id, t=0.0)
            recorded[trial_id] = samples
        writer.add_event("lease_change", {"to": "tab,2"})
    for trial_id in recorded:
        repo.finish_trial(trial_id, "ok", True)
    return recorded


def test_export_writes_every_file_with_headers_row_counts_and_a_complete_codebook(engine, tmp_path):
    recorded = _fill(engine)
    result = export_study(engine, tmp_path / "out")
    assert set(result.rows) == set(FILE_COLUMNS)
    for name, columns in FILE_COLUMNS.items():
        rows = _read(tmp_path / "out" / name)
        assert tuple(rows[0]) == columns, name
        assert len(rows) - 1 == result.rows[name], name
        assert all(len(r) == len(columns) for r in rows), name
    assert not list((tmp_path / "out").glob("*.part"))
    assert result.rows["samples.csv"] == sum(len(s) for s in recorded.values())
    assert result.rows["trials.csv"] == 2 and result.rows["events.csv"] == 3
    assert result.rows["participants.csv"] == result.rows["sessions.csv"] == 0
    assert result.rows["survey_responses.csv"] == result.rows["perception.csv"] == 0
    codebook = _read(tmp_path / "out" / "codebook.csv")
    described = {(r[0], r[1]) for r in codebook[1:]}
    wanted = {(f, c) for f, cols in FILE_COLUMNS.items() for c in cols}
    assert described == wanted
    assert len(codebook) - 1 == len(CODEBOOK) == len(wanted)
    for name, columns in FILE_COLUMNS.items():
        assert tuple(r[1] for r in codebook[1:] if r[0] == name) == columns, name
    units = {(r[0], r[1]): r[3] for r in codebook[1:]}
    assert units[("samples.csv", "t")] == "s" and units[("samples.csv", "theta_d")] == "rad"
    meaning = {(r[0], r[1]): r[4] for r in codebook[1:]}
    assert "empty = undefined" in meaning[("samples.csv", "theta_d")]
    assert "empty = no input" in meaning[("samples.csv", "input_age")]
    expected_route = {"sqlite": "sqlite-adbc-arrow", "postgresql": "postgresql-copy"}
    assert result.samples_route == expected_route[engine.dialect.name]


def test_every_codebook_row_names_the_codebook_version(engine, tmp_path):
    export_study(engine, tmp_path)
    with open(tmp_path / "codebook.csv", newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    assert rows and {r["codebook_version"] for r in rows} == {str(CODEBOOK_VERSION)}


def test_export_of_some_files_writes_only_those(engine, tmp_path):
    _fill(engine)
    wanted = [n for n in FILE_COLUMNS if n != "samples.csv"]
    result = export_study(engine, tmp_path / "out", files=wanted)
    assert sorted(result.rows) == sorted(wanted)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(wanted)
    with pytest.raises(ValueError, match=r"not exported files: sample\.csv"):
        export_study(engine, tmp_path / "no", files=["sample.csv"])
    assert not (tmp_path / "no").exists()


def test_exported_values_read_back_exactly(engine, tmp_path):
    recorded = _fill(engine)
    export_study(engine, tmp_path)
    rows = _read(tmp_path / "samples.csv")
    header = rows[0]
    by_key = {(int(r[0]), int(r[1])): dict(zip(header, r, strict=True)) for r in rows[1:]}
    keys = [(int(r[0]), int(r[1])) for r in rows[1:]]
    assert keys == sorted(keys), "samples.csv is ordered by (trial_id, tick)"
    for trial_id, samples in recorded.items():
        for s in samples:
            got = by_key[(trial_id, s.tick)]
            want = dict(zip(SAMPLE_COLUMNS, sample_row(trial_id, s), strict=True))
            for name in SAMPLE_COLUMNS:
                w, g = want[name], got[name]
                if w is None:
                    assert g == "", (s.tick, name)
                elif isinstance(w, bool):
                    assert g == ("1" if w else "0"), (s.tick, name)
                elif isinstance(w, float):
                    assert float(g) == w, (s.tick, name, g, w)
                elif isinstance(w, int):
                    assert int(g) == w
                else:
                    assert g == w
            assert got["theta_d"] == "" if math.isnan(s.theta_d) else float(got["theta_d"]) > 0
            assert (
                got["input_age"] == "" if math.isinf(s.input_age) else float(got["input_age"]) >= 0
            )
    trials = {
        int(r[0]): dict(zip(_read(tmp_path / "trials.csv")[0], r, strict=True))
        for r in _read(tmp_path / "trials.csv")[1:]
    }
    repo = Repository(engine)
    for trial_id, row in trials.items():
        t = repo.get_trial(trial_id)
        assert t is not None
        assert row["started_at"].endswith("Z")
        assert dt.datetime.fromisoformat(row["started_at"].replace("Z", "+00:00")) == t.started_at
        assert float(row["path_length_m"]) == t.path_length_m
        assert float(row["alpha_std"]) == t.alpha_std
        assert row["grasp_success"] == "1" and row["session_id"] == "" and row["status"] == "ok"
        assert json.loads(row["settings"]) == t.settings
    events = _read(tmp_path / "events.csv")
    header = events[0]
    last = dict(zip(header, events[-1], strict=True))
    assert (last["kind"], last["trial_id"], last["t"]) == ("lease_change", "", "")
    assert json.loads(last["detail"]) == {"to": "tab,2"}


def test_export_of_chosen_trials_only(engine, tmp_path):
    recorded = _fill(engine)
    _, second = sorted(recorded)
    result = export_study(engine, tmp_path, trial_ids=[second])
    assert result.rows["trials.csv"] == 1
    assert result.rows["samples.csv"] == len(recorded[second])
    assert result.rows["events.csv"] == 1  # the trial's own; lease_change had no trial
    assert {r[0] for r in _read(tmp_path / "samples.csv")[1:]} == {str(second)}
    empty = export_study(engine, tmp_path / "none", trial_ids=[])
    assert empty.rows["samples.csv"] == 0 and empty.rows["trials.csv"] == 0


def test_export_while_the_writer_is_recording(engine, tmp_path):
    """A live export sees a consistent prefix of each trial (no torn or duplicate rows)."""
    trial_id = new_trial(engine)
    stop = threading.Event()
    with SampleWriter(engine, interval_s=0.01) as writer:
        rec = writer.recorder_for(trial_id)

        def produce():
            i = 0
            while not stop.is_set():
                rec.append(make_sample(i))
                i += 1
                if i % 50 == 0:
                    stop.wait(0.005)

        producer = threading.Thread(target=produce)
        producer.start()
        try:
            stop.wait(0.3)
            result = export_study(engine, tmp_path)
        finally:
            stop.set()
            producer.join()
    ticks = [int(r[1]) for r in _read(tmp_path / "samples.csv")[1:]]
    assert ticks == list(range(len(ticks))) and len(ticks) == result.rows["samples.csv"] > 0


def _fill_many(engine, db_url, tmp_path, rows):
    """``rows`` realistic samples, fast: SQLite by the benchmark generator, PostgreSQL in SQL."""
    if engine.dialect.name == "sqlite":
        engine.dispose()
        make_sample_db(db_url.removeprefix("sqlite:///"), rows)
        return
    trial_id = new_trial(engine)
    floats = [c for c in SAMPLE_COLUMNS if c not in ("trial_id", "tick", "grasp_phase")]
    exprs = []
    for c in floats:
        col = SampleRow.__table__.c[c]
        if col.type.python_type is bool:
            exprs.append("(mod(g, 7) = 0)")
        else:
            exprs.append("CASE WHEN mod(g, 10) = 0 THEN NULL ELSE random() - 0.5 END")
    with engine.begin() as conn:
        conn.exec_driver_sql(
            f"INSERT INTO samples (trial_id, tick, grasp_phase, {', '.join(floats)}) "
            f"SELECT {trial_id}, g, 'idle', {', '.join(exprs)} "
            f"FROM generate_series(0, {rows - 1}) g"
        )


def test_export_memory_stays_flat(engine, db_url, tmp_path, record_property):
    rows = 300_000
    _fill_many(engine, db_url, tmp_path, rows)
    export_study(engine, tmp_path / "warm", trial_ids=[1, 2])  # load pyarrow, ADBC, pools
    with _RssSampler(period_s=0.005) as rss:
        result = export_study(engine, tmp_path / "big")
    assert result.rows["samples.csv"] == rows
    size = (tmp_path / "big" / "samples.csv").stat().st_size
    growth = rss.peak_bytes - rss.start_bytes
    record_property("csv_mb", size / 1e6)
    record_property("rss_growth_mb", growth / 1e6)
    assert size > 150e6, "the test table is too small to tell flat from not"
    # Flat: a few blocks in flight (~16k rows each) whatever the table size.
    assert growth < 0.4 * size, f"RSS grew {growth / 1e6:.0f} MB exporting {size / 1e6:.0f} MB"


def test_postgres_export_statement_casts_booleans_and_orders_rows():
    sql = samples_copy_sql([3, 1])
    assert "stale_input::int AS stale_input" in sql
    assert "WHERE trial_id IN (3,1)" in sql and "ORDER BY trial_id, tick" in sql
    assert sql.startswith("COPY (SELECT trial_id, tick, t, alpha")


def test_counts_match_the_database(engine, tmp_path):
    _fill(engine, (20, 30, 0))
    result = export_study(engine, tmp_path)
    with engine.connect() as conn:
        n_samples = conn.execute(select(func.count()).select_from(SampleRow)).scalar_one()
        n_trials = conn.execute(select(func.count()).select_from(Trial)).scalar_one()
        n_events = conn.execute(select(func.count()).select_from(Event)).scalar_one()
    assert (
        (result.rows["samples.csv"], result.rows["trials.csv"], result.rows["events.csv"])
        == (
            n_samples,
            n_trials,
            n_events,
        )
        == (50, 3, 4)
    )


@pytest.mark.parametrize("workers", [1, 3])
def test_sqlite_route_gives_the_same_file_with_any_number_of_workers(tmp_path, workers):
    from backend.export.csv import export_samples_sqlite  # noqa: PLC0415

    db = tmp_path / "w.db"
    make_sample_db(db, 40_000)
    export_samples_sqlite(str(db), tmp_path / "a.csv", workers=2, block_rows=16_384)
    export_samples_sqlite(str(db), tmp_path / "b.csv", workers=workers, block_rows=1000)
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
