"""Benchmarks of the storage layer: the writer's rate, and the sample database for the export.

Each returns a plain dict of figures; nothing here asserts on time (absolute
timings on a shared machine are noise). The comparison that matters is the
ratio measured in the same run on the same file: our export against
``sqlite3 -csv -header db "select * from samples"``.

``make_sample_db`` builds a realistic samples table fast: one 30 s trial at
500 Hz (15 000 ticks of smooth motion, noise, NaN theta_d, no-input ticks,
full-precision doubles) is generated with numpy and inserted, then copied
inside SQLite (``INSERT ... SELECT``, doubling) until the table has the rows
asked for; each copy is a new trial id, so the values repeat across trials.
"""

from __future__ import annotations

import logging
import math
import os
import resource
import shutil
import sqlite3
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import delete

from backend.control.sample import Sample
from backend.stats import percentiles
from backend.storage.db import make_engine, upgrade
from backend.storage.models import SAMPLE_COLUMNS, Trial
from backend.storage.repository import Repository
from backend.storage.rows import sample_rows
from backend.storage.writer import InsertMethod, SampleWriter

log = logging.getLogger(__name__)

Progress = Callable[[str], None]

#: Ticks in the generated base trial (30 s at 500 Hz).
TICKS_PER_TRIAL = 15_000
_PHASES = np.array(["idle", "approach", "close", "lift", "succeeded", "failed"], dtype=object)


def _say(progress: Progress | None, msg: str) -> None:
    log.info("%s", msg)
    if progress is not None:
        progress(msg)


def _base_trial_columns(m: int, seed: int) -> dict[str, np.ndarray]:
    """``m`` ticks of one plausible trial, one array per samples column."""
    rng = np.random.default_rng(seed)
    k = np.arange(m)
    t = k * 0.002
    cols: dict[str, np.ndarray] = {"tick": k, "t": t}
    cols["alpha"] = np.clip(0.5 + 0.3 * np.sin(t / 3) + 0.01 * rng.standard_normal(m), 0, 1)
    for i, c in enumerate(("joy_x", "joy_y", "joy_twist")):
        cols[c] = np.clip(np.sin(t * (0.7 + i * 0.3)) + 0.05 * rng.standard_normal(m), -1, 1)
    cols["grasp_button"] = (k % 5000) > 4900
    cols["input_age"] = np.where(k < 10, np.inf, rng.uniform(0, 0.02, m))
    for v in ("a_user", "a_robot", "a_out", "v_sent", "v_measured"):
        for j, ax in enumerate("xyz"):
            cols[f"{v}_{ax}"] = 0.1 * np.sin(t * (0.5 + j * 0.2) + len(v)) + 1e-3 * (
                rng.standard_normal(m)
            )
    cols["theta_d"] = np.where(rng.uniform(size=m) < 0.1, np.nan, rng.uniform(0, math.pi, m))
    for j, ax in enumerate("xyz"):
        cols[f"p_tcp_{ax}"] = (
            0.4 + 0.1 * np.cos(t * (0.3 + j * 0.1)) + 1e-5 * rng.standard_normal(m)
        )
    quat = rng.standard_normal((m, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    for j, ax in enumerate("wxyz"):
        cols[f"quat_tcp_{ax}"] = quat[:, j]
    for j in range(1, 8):
        cols[f"q{j}"] = np.sin(t * 0.2 * j) + 1e-4 * rng.standard_normal(m)
        cols[f"dq{j}"] = 0.2 * j * np.cos(t * 0.2 * j) + 1e-3 * rng.standard_normal(m)
    cols["gripper_opening"] = 0.085 - 1e-6 * k
    cols["grasp_phase"] = _PHASES[(k // 2500) % len(_PHASES)]
    cols["before_start"] = np.zeros(m, dtype=bool)
    for c in ("stale_input", "speed_limited", "workspace_limited", "goal_limited", "estop"):
        cols[c] = rng.uniform(size=m) < 0.05
    return cols


def _min_jerk(s: np.ndarray) -> np.ndarray:
    """The minimum-jerk profile 10 s^3 - 15 s^4 + 6 s^5 of ``s`` in [0, 1] (0 to 1)."""
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2)


def _recorded_trial_columns(m: int, seed: int) -> dict[str, np.ndarray]:
    """``m`` ticks of one trial shaped like the twin's recordings, one array per column.

    What the twin and the scripted participant write at 500 Hz: the TCP follows a
    smooth (minimum-jerk) path from home to a seeded goal, then the robot's own grasp
    (5 cm down, close, lift); the joystick holds gamepad-quantised values for a few
    hundred ms at a time and is released for the grasp; α stays at 0.5 but for a
    couple of dial steps; the orientation barely changes; the safety flags are false
    but for a stale input in the first ticks. Doubles are full precision (no rounding).
    """
    rng = np.random.default_rng(seed)
    k = np.arange(m)
    t = k * 0.002
    cols: dict[str, np.ndarray] = {"tick": k, "t": t}
    reach = int(m * 0.7)  # the participant's reach; then the grasp
    goal = np.array([0.45, 0.0, 0.05]) + rng.uniform(-0.15, 0.15, 3) * (1, 1, 0.2)
    home = np.array([0.30, 0.0, 0.30])
    s = _min_jerk(k / max(reach, 1))
    p = home[None, :] + s[:, None] * (goal - home)[None, :]
    g = np.clip((k - reach) / max(m - reach, 1), 0.0, 1.0)
    p[:, 2] += -0.05 * _min_jerk(g / 0.3) + 0.15 * _min_jerk((g - 0.6) / 0.4)
    v = np.gradient(p, 0.002, axis=0)
    for j, ax in enumerate("xyz"):
        cols[f"p_tcp_{ax}"] = p[:, j]
        cols[f"v_measured_{ax}"] = v[:, j]
        cols[f"v_sent_{ax}"] = np.concatenate([v[1:, j], v[-1:, j]])
    # the joystick: a new quantised reading every 100-400 ms while reaching, then released
    joy = np.zeros((m, 3))
    i = 0
    while i < reach:
        n = int(rng.integers(50, 200))
        direction = (goal - p[i])[:2]
        direction = direction / max(float(np.linalg.norm(direction)), 1e-9)
        raw = np.round(np.array([direction[0], direction[1], 0.0]) * 32767 * rng.uniform(0.4, 1))
        joy[i : min(i + n, reach)] = raw / 32767
        i += n
    alpha = np.full(m, 0.5)
    for step in sorted(rng.integers(0, reach, 2)):
        alpha[step:] = np.round(alpha[step] + rng.choice([-0.05, 0.05]), 2)
    cols["alpha"] = alpha
    for j, c in enumerate(("joy_x", "joy_y", "joy_twist")):
        cols[c] = joy[:, j]
    a_user = 0.1 * np.stack([joy[:, 0], joy[:, 1], np.zeros(m)], axis=1)
    a_robot = np.where((k < reach)[:, None], v, 0.0)
    a_out = alpha[:, None] * a_robot + (1 - alpha[:, None]) * a_user
    for name, a in (("a_user", a_user), ("a_robot", a_robot), ("a_out", a_out)):
        for j, ax in enumerate("xyz"):
            cols[f"{name}_{ax}"] = a[:, j]
    cols["grasp_button"] = (k >= reach) & (k < reach + 25)
    cols["input_age"] = np.where(k < 5, np.inf, (t % (1 / 60)) + 0.0004)
    nu, nr = np.linalg.norm(a_user, axis=1), np.linalg.norm(a_robot, axis=1)
    cos = np.einsum("ij,ij->i", a_user, a_robot) / np.maximum(nu * nr, 1e-12)
    cols["theta_d"] = np.where((nu > 1e-9) & (nr > 1e-9), np.arccos(np.clip(cos, -1, 1)), np.nan)
    yaw = 0.05 * s
    # gripper pointing down, turning slowly about z: q_z(yaw) * (0, 1, 0, 0)
    quat = (0.0 * yaw, np.cos(yaw / 2), np.sin(yaw / 2), 0.0 * yaw)
    for j, ax in enumerate("wxyz"):
        cols[f"quat_tcp_{ax}"] = quat[j]
    q_home = rng.uniform(-1, 1, 7)
    q_goal = q_home + rng.uniform(-0.6, 0.6, 7)
    for j in range(1, 8):
        q = q_home[j - 1] + s * (q_goal - q_home)[j - 1]
        cols[f"q{j}"] = q
        cols[f"dq{j}"] = np.gradient(q, 0.002)
    cols["gripper_opening"] = 0.085 - 0.035 * _min_jerk((g - 0.3) / 0.2)
    phase = np.full(m, "idle", dtype=object)
    phase[(g > 0) & (g < 0.3)] = "approach"
    phase[(g >= 0.3) & (g < 0.6)] = "close"
    phase[(g >= 0.6) & (g < 1.0)] = "lift"
    phase[g >= 1.0] = "succeeded"
    cols["grasp_phase"] = phase
    cols["before_start"] = np.zeros(m, dtype=bool)
    for c in ("speed_limited", "workspace_limited", "goal_limited", "estop"):
        cols[c] = np.zeros(m, dtype=bool)
    cols["stale_input"] = k < 5
    return cols


def _complete(cols: dict[str, np.ndarray], m: int) -> None:
    """Fill the columns the generators leave out, as a trial without them records them.

    The assistance's (migration 0006: the requested alpha ran, no cap, no goal
    inference) and the object's pose (migration 0007: not known, NULL).
    """
    cols.setdefault("alpha_used", np.asarray(cols["alpha"], dtype=float))
    cols.setdefault("alpha_capped", np.zeros(m, dtype=bool))
    for name in ("goal_posterior_1", "goal_posterior_2", "goal_posterior_3"):
        cols.setdefault(name, np.full(m, np.nan))
    cols.setdefault("goal_inferred", np.full(m, None, dtype=object))
    for name in SAMPLE_COLUMNS[SAMPLE_COLUMNS.index("object_x") :]:
        cols.setdefault(name, np.full(m, np.nan))


#: Distinct generated trials in a ``recorded`` sample database (then copied): more ticks
#: than a Parquet row group (65 536) apart, so no codec sees a trial repeated.
_RECORDED_BASE_TRIALS = 8


def make_sample_db(
    path: str | os.PathLike[str],
    rows: int,
    *,
    seed: int = 0,
    recorded: bool = False,
    progress: Progress | None = None,
) -> float:
    """Create (replacing) an SQLite database at ``path`` with ``rows`` samples; seconds taken.

    ``recorded=False``: one trial of noisy full-precision doubles (``_base_trial_columns``),
    copied; ``recorded=True``: ``_RECORDED_BASE_TRIALS`` distinct trials shaped like the
    twin's recordings (``_recorded_trial_columns``), copied.
    """
    t0 = time.perf_counter()
    path = os.fspath(path)
    for suffix in ("", "-wal", "-shm"):
        Path(path + suffix).unlink(missing_ok=True)
    upgrade(f"sqlite:///{path}")
    con = sqlite3.connect(path)
    try:
        con.execute("PRAGMA journal_mode=WAL")
        con.execute("PRAGMA synchronous=OFF")
        n_trials = max(1, -(-rows // TICKS_PER_TRIAL))
        con.executemany(
            "INSERT INTO trials (id, task, goal, alpha_mode, alpha_initial, control_rate_hz, "
            "robot, settings, started_at, status) VALUES (?, 'cylinder', 'far', 'dial', 0.5, "
            "500.0, 'twin', '{}', '2026-01-01 10:00:00.000000', 'ok')",
            [(i + 1,) for i in range(n_trials)],
        )
        m = min(rows, TICKS_PER_TRIAL)
        base = min(n_trials, _RECORDED_BASE_TRIALS) if recorded else 1
        marks = ", ".join("?" * len(SAMPLE_COLUMNS))
        have = 0
        for b in range(base):
            m_b = min(m, rows - have)
            if m_b <= 0:
                break
            if recorded:
                cols = _recorded_trial_columns(m_b, seed + b)
            else:
                cols = _base_trial_columns(m_b, seed)
            cols["trial_id"] = np.full(m_b, b + 1, dtype=np.int64)
            _complete(cols, m_b)
            lists = []
            for name in SAMPLE_COLUMNS:
                a = np.asarray(cols[name])
                if a.dtype == np.float64:
                    lists.append([x if math.isfinite(x) else None for x in a.tolist()])
                else:
                    lists.append(a.tolist())
            con.executemany(
                f"INSERT INTO samples ({', '.join(SAMPLE_COLUMNS)}) VALUES ({marks})",
                list(zip(*lists, strict=True)),
            )
            con.commit()
            have += m_b
        rest = ", ".join(SAMPLE_COLUMNS[1:])
        while have < rows:
            take = min(have, rows - have)
            offset = have // TICKS_PER_TRIAL  # whole trials so far
            con.execute(
                f"INSERT INTO samples (trial_id, {rest}) SELECT trial_id + {offset}, {rest} "
                f"FROM samples ORDER BY rowid LIMIT {take}"
            )
            con.commit()
            have += take
            _say(progress, f"generated {have:,} / {rows:,} samples")
        con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    finally:
        con.close()
    return time.perf_counter() - t0


class _RssSampler:
    """Peak resident set size of this process while running (Linux /proc; else getrusage)."""

    def __init__(self, period_s: float = 0.01) -> None:
        self.period_s = period_s
        self.page = os.sysconf("SC_PAGE_SIZE")
        self.start_bytes = self._rss()
        self.peak_bytes = self.start_bytes
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _rss(self) -> int:
        try:
            with open("/proc/self/statm") as f:
                return int(f.read().split()[1]) * self.page
        except OSError:  # pragma: no cover - not Linux
            return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.peak_bytes = max(self.peak_bytes, self._rss())

    def __enter__(self) -> _RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak_bytes = max(self.peak_bytes, self._rss())


def _drop_file(path: Path) -> None:
    path.unlink(missing_ok=True)


class _SampleFactory:
    """Realistic samples, built fast: a pool of arrays reused, tick and time fresh each call."""

    def __init__(self, seed: int = 0, pool: int = 256) -> None:
        rng = np.random.default_rng(seed)
        self.pool = [
            {
                name: rng.standard_normal(n)
                for name, n in (
                    ("a_user", 3),
                    ("a_robot", 3),
                    ("a_out", 3),
                    ("v_sent", 3),
                    ("v_measured", 3),
                    ("p_tcp", 3),
                    ("quat_tcp", 4),
                    ("q", 7),
                    ("dq", 7),
                )
            }
            for _ in range(pool)
        ]
        self.theta = rng.uniform(0, math.pi, pool).tolist()

    def __call__(self, tick: int, period_s: float) -> Sample:
        k = tick % len(self.pool)
        a = self.pool[k]
        return Sample(
            tick=tick,
            t=tick * period_s,
            alpha=0.5,
            joy_x=0.25,
            joy_y=-0.5,
            joy_twist=0.0,
            grasp_button=False,
            input_age=0.004,
            a_user=a["a_user"],
            a_robot=a["a_robot"],
            a_out=a["a_out"],
            v_sent=a["v_sent"],
            v_measured=a["v_measured"],
            theta_d=math.nan if k % 10 == 0 else self.theta[k],
            p_tcp=a["p_tcp"],
            quat_tcp=a["quat_tcp"],
            q=a["q"],
            dq=a["dq"],
            gripper_opening=0.085,
            grasp_phase="idle",
            stale_input=False,
            speed_limited=k % 7 == 0,
            workspace_limited=False,
            goal_limited=False,
        )


#: Samples per transaction in the writer bench's split phase (a simulated cohort's batch).
_SPLIT_BATCH = 200


def bench_writer(
    seconds: float = 5.0,
    rate_hz: float = 500.0,
    *,
    url: str | None = None,
    interval_s: float = 0.02,
    insert_method: InsertMethod = "auto",
    events_every: int = 100,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """The writer at the control rate, then flat out; figures.

    Phase 1, ``seconds`` s in real time: one sample every 1/``rate_hz`` s
    (and an event every ``events_every`` samples), as the control loop does;
    reports the time ``append`` took (µs; each call timed, so the timer's own
    floor is included; and 2000 appends back to back, ns each) and the
    commit-lag bound of the batches (ms). Phase 2, ``seconds`` s: samples
    enqueued as fast as a thread can make them (at most 5 000 waiting);
    reports the sustained committed rate (samples/s) and that rate as a
    multiple of ``rate_hz``. Phase 3: four times phase 1's samples flattened to
    rows (``sample_rows``) and then inserted (the writer's insert, one transaction
    per 200), each step timed apart in CPU time; reports µs per sample of each. The
    database is a temporary SQLite file unless ``url`` is given (its trial rows are
    deleted after).
    """
    tmp = None
    if url is None:
        tmp = tempfile.mkdtemp(prefix="soalab-bench-writer-")
        url = f"sqlite:///{tmp}/writer.db"
    engine = make_engine(url)
    figures: dict[str, Any] = {"database": engine.dialect.name, "rate_hz": rate_hz}
    trial_ids: list[int] = []
    try:
        upgrade(engine)
        repo = Repository(engine)
        make = _SampleFactory()
        period = 1.0 / rate_hz

        def new_trial() -> int:
            tid = repo.create_trial(
                task="bench",
                goal="none",
                alpha_mode="fixed",
                alpha_initial=0.5,
                control_rate_hz=rate_hz,
                robot="bench",
            )
            trial_ids.append(tid)
            return tid

        # Phase 1: real time.
        _say(progress, f"writer at {rate_hz:g} Hz for {seconds:g} s ...")
        writer = SampleWriter(engine, interval_s=interval_s, insert_method=insert_method)
        figures["insert_method"] = writer.insert_method
        tid = new_trial()
        rec = writer.recorder_for(tid)
        append_ns: list[int] = []
        n = round(seconds * rate_hz)
        t_start = time.perf_counter()
        for i in range(n):
            deadline = t_start + i * period
            delay = deadline - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            s = make(i, period)
            a0 = time.perf_counter_ns()
            rec.append(s)
            append_ns.append(time.perf_counter_ns() - a0)
            if events_every and i % events_every == 0:
                writer.add_event("alpha_change", {"to": 0.5}, trial_id=tid, t=s.t)
        # The same appends back to back: the cost of one append without the timer's floor.
        burst = [make(n + i, period) for i in range(2000)]
        a0 = time.perf_counter_ns()
        for s in burst:
            rec.append(s)
        burst_ns = (time.perf_counter_ns() - a0) / len(burst)
        writer.close(timeout=30.0)
        stats = writer.stats()
        lags = writer.commit_lags_ms()
        figures["realtime"] = {
            "append_ns_back_to_back": burst_ns,
            "samples": stats.committed_samples,
            "events": stats.committed_events,
            "batches": stats.batches,
            "failed_attempts": stats.failed_attempts,
            "append_us": {
                k: None if v is None else v / 1e3
                for k, v in percentiles([float(x) for x in append_ns], 50, 99).items()
            }
            | {"max": max(append_ns) / 1e3},
            "commit_lag_ms": percentiles(lags, 50, 99) | {"max": stats.max_commit_lag_ms},
        }

        # Phase 2: flat out.
        _say(progress, f"writer flat out for {seconds:g} s ...")
        writer = SampleWriter(engine, interval_s=interval_s, insert_method=insert_method)
        tid = new_trial()
        rec = writer.recorder_for(tid)
        stop = threading.Event()

        def produce() -> None:
            i = 0
            while not stop.is_set():
                if i - writer._committed_samples > 5_000:
                    time.sleep(0.001)
                    continue
                rec.append(make(i, period))
                i += 1

        producer = threading.Thread(target=produce, daemon=True)
        t0 = time.perf_counter()
        producer.start()
        time.sleep(seconds)
        stop.set()
        producer.join()
        writer.close(timeout=60.0)
        elapsed = time.perf_counter() - t0
        stats = writer.stats()
        rate = stats.committed_samples / elapsed
        lags = writer.commit_lags_ms()
        figures["flat_out"] = {
            "samples": stats.committed_samples,
            "seconds": elapsed,
            "samples_per_s": rate,
            "x_rate_hz": rate / rate_hz,
            "batches": stats.batches,
            "commit_lag_ms": percentiles(lags, 50, 99) | {"max": stats.max_commit_lag_ms},
        }
        _say(progress, f"  {rate:,.0f} samples/s committed = {rate / rate_hz:.0f}x {rate_hz:g} Hz")

        # Phase 3: the writer thread's two steps per sample, apart (CPU time of this thread).
        n_split = 4 * n
        _say(progress, f"flattening and inserting {n_split:,} samples apart ...")
        writer = SampleWriter(engine, interval_s=interval_s, insert_method=insert_method)
        tid = new_trial()
        items = [(tid, make(i, period)) for i in range(n_split)]
        flags = writer._flags
        c0 = time.thread_time()
        batches = [
            sample_rows(items[i : i + _SPLIT_BATCH], flags) for i in range(0, n_split, _SPLIT_BATCH)
        ]
        c1 = time.thread_time()
        for rows in batches:
            with engine.begin() as conn:
                writer._insert(conn, rows, [])
        c2 = time.thread_time()
        writer.close(timeout=30.0)
        figures["per_sample_us"] = {
            "samples": n_split,
            "batch": _SPLIT_BATCH,
            "flatten": (c1 - c0) / n_split * 1e6,
            "insert": (c2 - c1) / n_split * 1e6,
        }
        return figures
    finally:
        try:
            if trial_ids:
                with engine.begin() as conn:
                    conn.execute(delete(Trial).where(Trial.id.in_(trial_ids)))
        finally:
            engine.dispose()
            if tmp is not None:
                shutil.rmtree(tmp, ignore_errors=True)
