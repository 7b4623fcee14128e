"""A simulated cohort: N participants, K worker processes, one study database.

The main process opens the database (migrated to head; trials a cut run left
``running`` are marked interrupted, and their sessions recovered by the
runner, so that they wait for a re-run), enrols the participants (codes
``SIM001`` …, each seed drawn from the cohort's seed) and hands them to K
worker processes. Each worker takes one participant after another
(``SessionDriver``), each on a control service of its own (a new twin, a
simulated clock from 0: ``PacedClock``) and a study service on the same
database. The same seed and N give the same plans, answers and trials, sample
for sample, whichever worker ran whom. Progress comes back on a
queue: the main process draws a bar on stderr.

Ctrl-C stops cleanly: each worker stops its running trial (it is stored
``aborted``, its step waits for a re-run) and closes its storage; ``resume``
continues such a run, or one that was killed: finished participants are kept,
the one in flight resumes at its step.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import multiprocessing as mp
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Final

from backend.simulation.participant import SimulatedParticipant, stream
from backend.simulation.profile import SimulationProfile
from backend.study.plan import MAX_SEED

log = logging.getLogger(__name__)

#: The simulated participants' codes: ``SIM001`` …
CODE_PREFIX: Final = "SIM"
#: How long a worker waits for SQLite's write lock (ms): K workers share one file, and on
#: a loaded machine the other's commit can hold it longer than the service's default.
WORKER_BUSY_TIMEOUT_MS: Final = 120_000
#: How often a worker's sample writer commits (wall s): the writer's longest interval that
#: keeps the study's 100 ms bound; a simulated trial's 20 ms of wall hold ten times as many
#: ticks as the service's, so fewer, larger transactions cost less per sample.
WORKER_COMMIT_INTERVAL_S: Final = 0.05
#: How often the progress bar is redrawn (wall s).
PROGRESS_INTERVAL_S: Final = 0.5
#: How often a progress line is written when stderr is not a terminal (a log, wall s).
PROGRESS_LOG_INTERVAL_S: Final = 15.0


class CohortError(ValueError):
    """A cohort that cannot run as asked; the message says what to do."""


def participant_code(index: int) -> str:
    """The code of the cohort's participant ``index`` (from 0)."""
    return f"{CODE_PREFIX}{index + 1:03d}"


def participant_seed(cohort_seed: int, index: int) -> int:
    """The plan seed of the cohort's participant ``index``: a pure function of the cohort seed."""
    return int(stream(cohort_seed, "participant", index).integers(0, MAX_SEED, endpoint=True))


@dataclass(frozen=True)
class Job:
    """One participant for a worker to run."""

    participant_id: int
    code: str
    seed: int


@dataclass
class CohortResult:
    """What a cohort run did: this run's trials and time, participants completed in D."""

    participants: int
    trials: int
    simulated_s: float
    wall_s: float
    workers: int
    completed: bool
    worker_utilisation: list[float] = field(default_factory=list)
    #: Simulated s per CPU s of physics + IK alone, measured in the workers (mean).
    physics_only_rtf: float | None = None
    #: CPU seconds each worker process used (all its threads), start to end.
    worker_cpu_s: list[float] = field(default_factory=list)

    @property
    def simulated_s_per_cpu_s(self) -> float | None:
        """Simulated trial seconds per CPU second of the workers: the code's speed, whatever
        else the machine runs (a cohort on K free cores runs at most K times this)."""
        cpu = sum(self.worker_cpu_s)
        return self.simulated_s / cpu if cpu > 0 else None

    @property
    def share_of_physics_only(self) -> float | None:
        """The cohort's real-time factor per busy worker as a share of the physics-only one."""
        busy = sum(self.worker_utilisation)
        if not self.physics_only_rtf or busy <= 0:
            return None
        return self.realtime_factor / busy / self.physics_only_rtf

    @property
    def realtime_factor(self) -> float:
        """Simulated seconds of trials per wall second."""
        return self.simulated_s / self.wall_s if self.wall_s > 0 else 0.0

    def to_json(self) -> dict[str, Any]:
        """The ``--json`` line of ``soalab simulate cohort``."""
        return {
            "participants": self.participants,
            "trials": self.trials,
            "simulated_s": round(self.simulated_s, 3),
            "wall_s": round(self.wall_s, 3),
            "realtime_factor": round(self.realtime_factor, 3),
            "workers": self.workers,
        }


def enrol_cohort(url: str, participants: int, seed: int, *, resume: bool) -> tuple[list[Job], int]:
    """Open the database, recover cut sessions, enrol the cohort; (jobs to run, done already)."""
    from backend.storage.store import DatabaseTrialStore  # noqa: PLC0415
    from backend.study.service import StudyService  # noqa: PLC0415
    from backend.study.store import StudyStore  # noqa: PLC0415

    store = DatabaseTrialStore.open(url, writer=True)
    try:
        study = StudyService(StudyStore(store.engine), None)
        existing = {p["code"]: p for p in study.participants()}
        if existing and not resume:
            raise CohortError(
                f"the database already holds {len(existing)} participant(s): continue that "
                "cohort with --resume, or give an empty --data-dir"
            )
        cut = study.recover()
        if cut:
            log.warning("sessions %s were cut; their trials are run again", cut)
        done = {s["participant_id"] for s in study.sessions() if s["status"] == "completed"}
        jobs, finished = [], 0
        for i in range(participants):
            code, s = participant_code(i), participant_seed(seed, i)
            row = existing.get(code)
            if row is None:
                row = study.enrol(code, s, notes="simulated participant (soalab simulate cohort)")
            elif row["seed"] != s:
                raise CohortError(
                    f"participant {code} in the database has seed {row['seed']}, not {s}: "
                    "it is another cohort (other --seed); give its seed or an empty --data-dir"
                )
            if row["id"] in done:
                finished += 1
            else:
                jobs.append(Job(int(row["id"]), code, s))
    finally:
        store.close()
    return jobs, finished


def _worker(
    index: int,
    url: str,
    profile_json: str,
    control_rate_hz: float,
    jobs: Any,
    events: Any,
    stop: Any,
) -> None:
    """One worker process: participant after participant, each on a control service of its own."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the main process stops us through ``stop``
    from backend.control.loop import LoopConfig  # noqa: PLC0415
    from backend.control.service import ControlService  # noqa: PLC0415
    from backend.robots.twin import TwinRobot  # noqa: PLC0415
    from backend.simulation.session import (  # noqa: PLC0415
        PacedClock,
        SessionDriver,
        TrialDone,
        TrialSticks,
    )
    from backend.storage.db import make_engine  # noqa: PLC0415
    from backend.storage.store import DatabaseTrialStore  # noqa: PLC0415
    from backend.storage.writer import SampleWriter  # noqa: PLC0415
    from backend.study.service import StudyService  # noqa: PLC0415
    from backend.study.store import StudyStore  # noqa: PLC0415

    wall0, cpu0 = time.perf_counter(), time.process_time()
    # A collection longer than a 2 ms tick is worth a warning in the service, where time is
    # real; on a simulated clock it delays nothing but the cohort.
    logging.getLogger("backend.control.gc_watch").setLevel(logging.ERROR)
    profile = SimulationProfile.model_validate_json(profile_json)
    # Not ``DatabaseTrialStore.open``: that marks every running trial interrupted, the other
    # workers' too. The main process migrated the database and recovered it before we started.
    engine = make_engine(url, busy_timeout_ms=WORKER_BUSY_TIMEOUT_MS)
    store = DatabaseTrialStore(engine, SampleWriter(engine, interval_s=WORKER_COMMIT_INTERVAL_S))
    robot = TwinRobot(control_rate_hz=control_rate_hz)
    config = LoopConfig(rate_hz=robot.control_rate_hz)
    sticks = TrialSticks(config.v_max)
    events.put(("baseline", index, physics_only_rtf(robot)))
    robot.disconnect()  # each session connects afresh: a new twin, as the first one had
    study_store = StudyStore(engine)
    trial_table = store

    def trial_field(name: str) -> Callable[[int], float | None]:
        def read(trial_id: int) -> float | None:
            trial = trial_table.get_trial(trial_id)
            value = None if trial is None else trial.get(name)
            return None if value is None else float(value)

        return read

    def session_services() -> tuple[ControlService, SessionDriver]:
        """A control service of the session's own (a new twin, loop time from 0) and its driver.

        A participant's trials are then the same whichever worker runs them, and after
        whom: a service carried over would start each session at the loop time (and from
        the loop state) the worker's previous participants left.
        """
        clock = PacedClock()
        control = ControlService(
            robot,
            store,
            config=config,
            clock=clock,
            rehearsal=True,
            scripted=sticks,
            settings_snapshot={"simulated_cohort": True, "control_rate_hz": control_rate_hz},
        )
        clock.busy = lambda: control.current_trial_id is not None
        driver = SessionDriver(
            StudyService(study_store, control),
            control,
            sticks,
            trial_duration=trial_field("duration_s"),
            trial_theta_d=trial_field("theta_d_mean_rad"),
        )
        return control, driver

    stop_flag = threading.Event()

    def watch_stop() -> None:
        stop.wait()
        stop_flag.set()

    threading.Thread(target=watch_stop, name="soalab-cohort-stop", daemon=True).start()
    try:
        while not stop_flag.is_set():
            try:
                job = jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            if job is None:
                break
            participant = SimulatedParticipant(job.seed, profile)
            code = job.code

            def on_trial(done: TrialDone, code: str = code) -> None:
                events.put(("trial", index, code, done.status, done.duration_s))

            control, driver = session_services()
            control.start()
            try:
                finished = driver.run(
                    job.participant_id, participant, on_trial=on_trial, stop=stop_flag
                )
            finally:
                control.shutdown()
                # The loop froze everything alive at its start (``gc.freeze``), this service
                # too, which only cycles reach: give it back to the collector before the next.
                del control, driver
                gc.unfreeze()
                gc.collect()
            events.put(("participant", index, job.code, finished))
    except BaseException as exc:
        events.put(("error", index, f"{type(exc).__name__}: {exc}"))
        raise
    finally:
        store.close()
        wall = time.perf_counter() - wall0
        cpu = time.process_time() - cpu0
        events.put(("worker_done", index, cpu / wall if wall > 0 else 0.0, cpu))


def physics_only_rtf(robot: Any, simulated_s: float = 2.0) -> float:
    """Simulated s per CPU s of the twin's physics + IK alone (read, command): the baseline.

    Measured in each worker at its start, on the same loaded machine as the
    cohort, so that the cohort's real-time factor can be read against it.
    """
    import numpy as np  # noqa: PLC0415

    robot.connect()
    robot.reset("tomato_paste", "default")
    dt = 1.0 / robot.control_rate_hz
    v = np.array([0.02, 0.0, 0.0])
    cpu0 = time.process_time()
    for _ in range(int(simulated_s * robot.control_rate_hz)):
        robot.read_state()
        robot.command_velocity(v, dt)
    cpu = time.process_time() - cpu0
    robot.reset("cylinder", "far")
    return simulated_s / cpu if cpu > 0 else float("inf")


def _bar(done: int, total: int, width: int = 24) -> str:
    filled = int(width * done / total) if total else width
    return "#" * filled + "-" * (width - filled)


def run_cohort(
    url: str,
    participants: int,
    *,
    seed: int = 0,
    workers: int | None = None,
    profile: SimulationProfile | None = None,
    resume: bool = False,
    control_rate_hz: float = 500.0,
    progress: Callable[[str], None] | None = None,
    progress_interval_s: float = PROGRESS_INTERVAL_S,
    stop: threading.Event | None = None,
) -> CohortResult:
    """Run the cohort into the database at ``url``; see the module docstring.

    ``progress`` gets a one-line status every ``progress_interval_s`` and once
    at the end (the CLI draws it over itself on a terminal's stderr). A
    ``KeyboardInterrupt`` (or ``stop`` set) stops the workers cleanly and
    returns with ``completed`` False.
    """
    if participants < 1:
        raise CohortError(f"a cohort needs at least 1 participant, got {participants}")
    workers = workers or os.cpu_count() or 1
    profile = profile or SimulationProfile()
    wall0 = time.perf_counter()
    jobs_todo, finished = enrol_cohort(url, participants, seed, resume=resume)
    workers = max(1, min(workers, len(jobs_todo))) if jobs_todo else 0
    ctx = mp.get_context("spawn")
    jobs: Any = ctx.Queue()
    events: Any = ctx.Queue()
    stop_event = ctx.Event()
    for job in jobs_todo:
        jobs.put(job)
    for _ in range(workers):
        jobs.put(None)
    procs = [
        ctx.Process(
            target=_worker,
            args=(i, url, profile.model_dump_json(), control_rate_hz, jobs, events, stop_event),
            name=f"soalab-cohort-{i}",
            daemon=True,
        )
        for i in range(workers)
    ]
    for p in procs:
        p.start()
    trials, simulated_s, utilisation = 0, 0.0, [0.0] * workers
    cpu_s = [0.0] * workers
    running = set(range(workers))
    errors: list[str] = []
    baselines: list[float] = []
    interrupted = False
    last_draw = 0.0

    def draw() -> None:
        if progress is None:
            return
        wall = time.perf_counter() - wall0
        rtf = simulated_s / wall if wall > 0 else 0.0
        progress(
            f"[{_bar(finished, participants)}] participants {finished}/{participants}  "
            f"trials {trials}  simulated {simulated_s:,.0f} s  wall {wall:,.0f} s  "
            f"real-time factor {rtf:.1f}x  workers {workers}"
        )

    try:
        while running:
            if stop is not None and stop.is_set() and not stop_event.is_set():
                stop_event.set()
                interrupted = True
            try:
                event = events.get(timeout=0.2)
            except queue.Empty:
                event = None
            if event is not None:
                kind, index = event[0], event[1]
                if kind == "trial":
                    trials += 1
                    simulated_s += event[4]
                elif kind == "participant":
                    finished += 1 if event[3] else 0
                elif kind == "error":
                    errors.append(f"worker {index}: {event[2]}")
                    stop_event.set()
                elif kind == "baseline":
                    baselines.append(event[2])
                elif kind == "worker_done":
                    utilisation[index], cpu_s[index] = event[2], event[3]
                    running.discard(index)
            for i in list(running):
                if not procs[i].is_alive() and procs[i].exitcode not in (None, 0):
                    errors.append(f"worker {i} died (exit code {procs[i].exitcode})")
                    running.discard(i)
                    stop_event.set()
            now = time.perf_counter()
            if now - last_draw >= progress_interval_s:
                last_draw = now
                draw()
    except KeyboardInterrupt:
        interrupted = True
        stop_event.set()
        with contextlib.suppress(KeyboardInterrupt):
            _drain(events, procs, running, utilisation, cpu_s)
    for p in procs:
        p.join(30.0)
        if p.is_alive():  # pragma: no cover - a worker that does not stop
            p.kill()
    draw()
    if errors:
        raise CohortError(
            "; ".join(errors) + ": the data so far is kept; run again with --resume to continue"
        )
    return CohortResult(
        participants=finished,
        trials=trials,
        simulated_s=simulated_s,
        wall_s=time.perf_counter() - wall0,
        workers=workers,
        completed=not interrupted and finished == participants,
        worker_utilisation=utilisation,
        physics_only_rtf=sum(baselines) / len(baselines) if baselines else None,
        worker_cpu_s=cpu_s,
    )


def _drain(
    events: Any,
    procs: list[Any],
    running: set[int],
    utilisation: list[float],
    cpu_s: list[float],
) -> None:
    """After a stop: collect the workers' last reports until they have all exited."""
    deadline = time.monotonic() + 60.0
    while running and time.monotonic() < deadline:
        try:
            event = events.get(timeout=0.2)
        except queue.Empty:
            for i in list(running):
                if not procs[i].is_alive():
                    running.discard(i)
            continue
        if event[0] == "worker_done":
            utilisation[event[1]], cpu_s[event[1]] = event[2], event[3]
            running.discard(event[1])


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use `soalab simulate cohort`")
