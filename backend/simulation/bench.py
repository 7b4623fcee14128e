"""``soalab bench cohort-tick``: what one cohort worker costs per simulated second.

Runs one simulated participant's session in this process through the very
code a cohort worker runs (``backend.simulation.cohort._worker``: the control
service on the twin with the paced clock, the study service, the sample
writer, SQLite in a temporary directory), and measures CPU time, not wall
time, so that a machine shared with other work still gives a figure of the
code: simulated trial seconds per CPU second of the whole process (every
thread: the control loop, the writer, the trial closing, the session's own
study work), next to the physics + IK alone measured in the same process.

A cohort's real-time factor on K cores is at most K times the first figure.
Where /proc has the threads' CPU times (Linux), the CPU time is also split by
thread, read every ``THREAD_SAMPLE_S``: the control loop, the sample writer,
the trial closing and the session's study work.
"""

from __future__ import annotations

import os
import queue
import signal
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from backend.simulation.cohort import _worker, enrol_cohort
from backend.simulation.profile import SimulationProfile

#: How often the threads' CPU times are read (wall s).
THREAD_SAMPLE_S = 0.1
#: The worker's threads by name, as the figures call them.
THREAD_ROLES = {
    "soalab-control": "control_loop",
    "sample-writer": "sample_writer",
    "soalab-trials": "trial_closing",
    "MainThread": "session_and_study",
}


class _ThreadCpu:
    """The CPU time of each of this process's threads, read from /proc while they run."""

    def __init__(self) -> None:
        self._tick = os.sysconf("SC_CLK_TCK")
        self.last: dict[int, float] = {}
        self.names: dict[int, str] = {}
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-thread-cpu", daemon=True)

    @staticmethod
    def available() -> bool:
        return os.path.isdir("/proc/self/task")

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._done.set()
        self._thread.join(5.0)

    def _run(self) -> None:
        while True:
            self.read()
            if self._done.wait(THREAD_SAMPLE_S):
                return

    def read(self) -> None:
        for t in threading.enumerate():
            if t.native_id is not None:
                self.names[t.native_id] = t.name
        for tid in os.listdir("/proc/self/task"):
            try:
                with open(f"/proc/self/task/{tid}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:  # the thread ended
                continue
            self.last[int(tid)] = (int(fields[11]) + int(fields[12])) / self._tick

    def by_role(self, since: dict[int, float]) -> dict[str, float]:
        """CPU s per thread role since ``since`` (a copy of ``last``); the rest as "other"."""
        out: dict[str, float] = dict.fromkeys([*THREAD_ROLES.values(), "other"], 0.0)
        for tid, cpu in self.last.items():
            role = THREAD_ROLES.get(self.names.get(tid, ""), "other")
            out[role] += cpu - since.get(tid, 0.0)
        return {k: round(v, 2) for k, v in out.items()}


class _Events:
    """The worker's progress queue, read as it is written: counts trials, stops after N."""

    def __init__(self, max_trials: int | None, stop: threading.Event) -> None:
        self.max_trials = max_trials
        self.stop = stop
        self.trials = 0
        self.simulated_s = 0.0
        self.physics_only_rtf: float | None = None
        self.errors: list[str] = []
        self.threads = _ThreadCpu() if _ThreadCpu.available() else None
        self.threads_at_start: dict[int, float] = {}
        #: Process CPU time (s) when the worker was ready (after its set-up and baseline).
        self.cpu_at_start: float | None = None
        self.wall_at_start: float | None = None

    def put(self, event: tuple[Any, ...]) -> None:
        kind = event[0]
        if kind == "baseline":
            self.physics_only_rtf = float(event[2])
            self.cpu_at_start, self.wall_at_start = time.process_time(), time.perf_counter()
            if self.threads is not None:
                self.threads.read()
                self.threads_at_start = dict(self.threads.last)
                self.threads.start()
        elif kind == "trial":
            self.trials += 1
            self.simulated_s += float(event[4])
            if self.max_trials is not None and self.trials >= self.max_trials:
                self.stop.set()
        elif kind == "error":
            self.errors.append(str(event[2]))


def bench_cohort_tick(
    *, trials: int | None = None, seed: int = 0, control_rate_hz: float = 500.0
) -> dict[str, Any]:
    """Run one participant (its first ``trials`` trials; None: all) and return the figures."""
    if trials is not None and trials < 1:
        raise ValueError(f"trials must be at least 1, got {trials}")
    stop = threading.Event()
    events = _Events(trials, stop)
    sigint = signal.getsignal(signal.SIGINT)  # the worker ignores Ctrl-C; give it back after
    with tempfile.TemporaryDirectory(prefix="soalab-bench-cohort-") as tmp:
        url = f"sqlite:///{Path(tmp) / 'soalab.db'}"
        jobs_todo, _ = enrol_cohort(url, 1, seed, resume=False)
        jobs: queue.Queue[Any] = queue.Queue()
        for job in jobs_todo:
            jobs.put(job)
        jobs.put(None)
        try:
            _worker(
                0,
                url,
                SimulationProfile().model_dump_json(),
                control_rate_hz,
                jobs,
                events,
                stop,
            )
        finally:
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGINT, sigint)
        cpu_end, wall_end = time.process_time(), time.perf_counter()
        if events.threads is not None and events.threads_at_start:
            events.threads.stop()
            events.threads.read()
    if events.errors:
        raise RuntimeError("; ".join(events.errors))
    assert events.cpu_at_start is not None and events.wall_at_start is not None
    cpu_s = cpu_end - events.cpu_at_start
    wall_s = wall_end - events.wall_at_start
    per_cpu = events.simulated_s / cpu_s if cpu_s > 0 else 0.0
    physics = events.physics_only_rtf
    return {
        "trials": events.trials,
        "simulated_s": round(events.simulated_s, 3),
        "cpu_s": round(cpu_s, 3),
        "wall_s": round(wall_s, 3),
        "simulated_s_per_cpu_s": round(per_cpu, 3),
        "physics_only_simulated_s_per_cpu_s": None if physics is None else round(physics, 3),
        "share_of_physics_only": None if not physics else round(per_cpu / physics, 3),
        "load_average_1min": round(os.getloadavg()[0], 2),
        # Read every THREAD_SAMPLE_S: a thread's last fraction of a sample before it ended
        # is missing, so the parts sum to a little less than cpu_s.
        "cpu_s_by_thread": None
        if events.threads is None
        else events.threads.by_role(events.threads_at_start),
    }
