"""The running teleoperation service: the control loop on its own thread, and trials around it.

The loop ticks for as long as the service runs, so the 3D view stays live and
the arm is held; between trials its input is gated off (the arm holds still
and nothing is recorded).

A trial is *armed* before it starts (``arm``; ``start_trial`` arms it itself
when nobody did): its scene is set up, its dial starts at the trial's initial
alpha, and from then on the dial is live (it sets the loop's alpha, which the
participant's display shows) while the arm holds still. The armed ticks are
kept (the newest ``PRE_START_MAX_S`` seconds of them) with the dial's
``alpha_change`` events, and stored with the trial when it starts: the samples
marked ``before_start`` and numbered -n..-1, the events with
``"before_start": true`` in their detail. An absolute dial (a throttle) cannot
be reset from here: a dial trial does not start until it reads within
``DIAL_START_TOLERANCE`` of the initial alpha, unless the experimenter
overrides that (recorded in the trial's ``trial_start`` event).

Where the trial stands (idle, armed, running, or under the e-stop) is a
``backend.control.trial_state.TrialStateMachine``: a request its state does not
allow is refused before anything changes. The input hub is handed in by the
composition root (``backend.runtime``), which also gives it to the server's
input devices; the blinding switch is ``set_blind``.

Requests from other threads (the API, the view) never touch the robot
directly: they are queued as intents and applied by the control thread at the
start of its next tick. Storage work (creating and
closing trial rows) happens on the caller's thread or on a supervisor thread,
never on the control thread, which only enqueues samples and events.
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np

from backend.control.assistance import Assistance, AssistanceError
from backend.control.errors import DialNotAtStartError, ServiceError
from backend.control.gc_watch import GcWatch
from backend.control.loop import (
    Clock,
    ControlLoop,
    LoopConfig,
    RealTimeClock,
    RunStats,
)
from backend.control.realtime import hold_cpu_wakeup_latency, raise_thread_priority
from backend.control.sample import Sample
from backend.control.trial_state import (
    FINISHED_PHASES,
    ArmedTrial,
    RunningTrial,
    TrialState,
    TrialStateMachine,
    tick_events,
)
from backend.inputs.hub import InputHub
from backend.inputs.scripted import DialPolicy, ParticipantProfile, ScriptedParticipant
from backend.inputs.state import InputSource, InputState
from backend.robots.base import Robot, RobotError
from backend.stats import percentiles
from backend.storage.recorder import NullRecorder, Recorder
from backend.vocabulary import AlphaMode, EventKind, GraspPhase
from backend.vocabulary import TrialStatus as TrialStatusValue
from sim.tasks import TASK_NAMES, goal_names, goal_position

log = logging.getLogger(__name__)

#: Live figures hidden from a blind experimenter: alpha, and what it could be read from
#: (the blend a_out of a_user and a_robot, and their angle theta_d).
BLINDED_LIVE_FIELDS = (
    "alpha",
    "a_user",
    "a_robot",
    "a_out",
    "theta_d_rad",
    "alpha_used",
    "alpha_capped",
)
TrialStatus = Literal["ok", "aborted", "interrupted"]
#: How close an absolute dial must be to the trial's initial alpha for the trial to start.
DIAL_START_TOLERANCE = 0.025
#: How much of the armed time before a start is kept as ``before_start`` samples (s of loop
#: time): the seconds before the start at the full rate, without letting a long wait (the
#: object being placed) outweigh the trial itself; ``alpha_change`` events cover it all.
PRE_START_MAX_S = 10.0


#: Makes a rehearsal trial's scripted participant: ``(trial_id, spec, start_t) -> participant``.
ScriptedFactory = Callable[[int, "TrialSpec", float], ScriptedParticipant]


class TrialStore(Protocol):
    """What the service needs from storage."""

    def create_trial(
        self,
        spec: TrialSpec,
        *,
        robot: str,
        rate_hz: float,
        settings: dict,
        study: Mapping[str, Any] | None = None,
        with_trial: Callable[[Any, int], object] | None = None,
    ) -> int:
        """Insert a running trial and commit it; return its id.

        ``with_trial(conn, trial_id)`` writes in the same transaction (both or neither).
        """
        ...

    def recorder_for(self, trial_id: int) -> Recorder:
        """A non-blocking recorder that writes ``trial_id``'s samples."""
        ...

    def add_event(
        self, kind: str, *, trial_id: int | None, t: float | None, detail: dict[str, Any]
    ) -> None:
        """Record an event (must not block: the control thread calls it)."""
        ...

    def finish_trial(
        self,
        trial_id: int,
        status: str,
        grasp_success: bool | None,
        *,
        grasp_success_first_close: bool | None = None,
    ) -> None:
        """Wait for the trial's samples to be committed, then close it with its metrics."""
        ...


#: The paper's arbitration: no cap on alpha, the trial's goal known to the robot.
NO_ASSISTANCE = Assistance()


@dataclass(frozen=True)
class TrialSpec:
    """What the experimenter asks for: object, goal pose, and how alpha is set.

    ``show_alpha`` False hides alpha from the participant's display (the
    perception test); ``blind`` also hides it from the experimenter's live
    state, until the next trial or an explicit unblinding.
    """

    task: str
    goal: str
    alpha_mode: str = AlphaMode.DIAL  # an AlphaMode
    #: The fixed alpha, or where the dial starts.
    alpha: float = 0.5
    show_alpha: bool = True
    blind: bool = False
    #: Beyond the paper: the agency cap on alpha, goal inference (default: neither).
    assistance: Assistance = NO_ASSISTANCE

    def __post_init__(self) -> None:
        if self.task not in TASK_NAMES:
            raise ServiceError(f"unknown task {self.task!r}; known: {', '.join(TASK_NAMES)}")
        if self.goal not in goal_names(self.task):
            raise ServiceError(
                f"task {self.task!r} has no goal {self.goal!r}; "
                f"known: {', '.join(goal_names(self.task))}"
            )
        if self.alpha_mode not in tuple(AlphaMode):
            raise ServiceError(
                f"alpha_mode must be one of {', '.join(AlphaMode)}, got {self.alpha_mode!r}"
            )
        if not (isinstance(self.alpha, (int, float)) and 0.0 <= self.alpha <= 1.0):
            raise ServiceError(f"alpha must be in [0, 1], got {self.alpha!r}")
        if not isinstance(self.show_alpha, bool) or not isinstance(self.blind, bool):
            raise ServiceError("show_alpha and blind must be true or false")
        if not isinstance(self.assistance, Assistance):
            raise ServiceError(f"assistance must be an Assistance, got {self.assistance!r}")
        try:
            self.assistance.check_trial_goal(self.task, self.goal)
        except AssistanceError as exc:
            raise ServiceError(str(exc)) from None


class _GatedInput:
    """Passes its source's input through only while a trial runs (otherwise: no input).

    The source is the input hub, or the scripted participant in a rehearsal.
    """

    def __init__(self, source: InputSource) -> None:
        self.source = source
        self.open = False

    def read(self, now: float) -> InputState | None:
        return self.source.read(now) if self.open else None


class _SwitchRecorder:
    """Forwards to the current trial's recorder; drops samples between trials."""

    def __init__(self) -> None:
        self.target: Recorder = NullRecorder()

    def append(self, sample: Sample) -> None:
        self.target.append(sample)


class ControlService:
    """Owns the robot, the loop thread, the input hub and the trial in progress."""

    def __init__(
        self,
        robot: Robot,
        store: TrialStore,
        *,
        config: LoopConfig | None = None,
        clock: Clock | None = None,
        settings_snapshot: dict[str, Any] | None = None,
        rehearsal: bool = False,
        cpu_wakeup_latency_us: int = -1,
        hub: InputHub | None = None,
        scripted: ScriptedFactory | None = None,
    ) -> None:
        """``hub`` is where the participant's input arrives (stamped on ``clock``, which it
        must share); None: a hub of its own on ``clock`` (for tools and tests)."""
        self.robot = robot
        #: Makes the scripted participant of each rehearsal trial (None: the default one).
        self._scripted_factory = scripted
        #: The CPU wake-up latency limit held while the loop runs (µs; -1: none).
        self.cpu_wakeup_latency_us = cpu_wakeup_latency_us
        #: A scripted participant drives every trial (a dry run of the protocol, no people).
        self.rehearsal = rehearsal
        #: The scripted participant's eyes (a tick listener) while it drives a trial.
        self._scripted_sees: Callable[[Sample], None] | None = None
        self._alpha_shown = True
        self._blind = False
        self._trial_end_listeners: list[Callable[[int, str, bool | None], None]] = []
        self.store = store
        self.clock: Clock = clock or RealTimeClock()
        # A clock that idles until there is work (a simulated cohort's, between trials) has a
        # ``wake()``: every intent calls it, so the intent runs at the next tick.
        self._wake_clock: Callable[[], None] = getattr(self.clock, "wake", None) or _no_wake
        self.settings_snapshot = settings_snapshot or {}
        #: The participant's input: the driving lease and the driver's newest input.
        self.hub = hub if hub is not None else InputHub(self.clock.now)
        self.hub.add_lease_listener(self._lease_changed)
        self._gate = _GatedInput(self.hub)
        self._recorder = _SwitchRecorder()
        self._intents: queue.SimpleQueue[tuple[Callable[[], Any], Future[Any]]] = (
            queue.SimpleQueue()
        )
        self._finishing: queue.SimpleQueue[tuple[int, str, bool | None, bool | None] | None] = (
            queue.SimpleQueue()
        )
        #: The trial's state (idle, armed, running, estop), changed on the control thread.
        self._trials: TrialStateMachine[TrialSpec] = TrialStateMachine()
        self._task, self._goal = "cylinder", "far"
        self._prev: Sample | None = None
        self._grasp_refusals_seen = 0
        self._tick_times: list[float] = []
        self.loop_hz = math.nan
        self._thread: threading.Thread | None = None
        self._supervisor: threading.Thread | None = None
        self._loop_error: BaseException | None = None
        self._tick_listeners: list[Callable[[Sample], None]] = []
        #: The loop's timing over its newest minute (500 Hz), for the health figures.
        self.run_stats = RunStats.bounded(30_000)
        #: Receipt-to-use latency of each new input (s): its age at the first tick using it.
        self.input_latency_s: deque[float] = deque(maxlen=30_000)
        self._last_t_read = math.nan
        #: The robot's fault the control thread has seen (and recorded), or None.
        self._robot_fault: str | None = None
        self._missed_at_reset = 0
        self._missed_waiting_at_reset = 0
        self._ticks_at_reset = 0
        self.loop = ControlLoop(
            robot,
            self._gate,
            self._recorder,
            goal_position(self._task, self._goal),
            config=config or LoopConfig(rate_hz=robot.control_rate_hz),
            clock=self.clock,
            on_tick=self._on_tick,
            on_input_refused=self._input_refused,
        )
        #: The process's garbage collections while the loop runs (they hold the GIL).
        self.gc_watch = GcWatch(warn_after_s=self.loop.config.period_s)

    # --- life cycle ---------------------------------------------------------------

    def start(self) -> None:
        """Connect the robot, set up the default scene and start the loop thread."""
        self.robot.connect()
        self.robot.reset(self._task, self._goal)
        self._supervisor = threading.Thread(
            target=self._supervise, name="soalab-trials", daemon=True
        )
        self._supervisor.start()
        self._thread = threading.Thread(target=self._run_loop, name="soalab-control", daemon=True)
        self._thread.start()

    def shutdown(self, timeout_s: float = 10.0) -> None:
        """End a running trial as interrupted, stop the loop and the arm, close storage work."""
        if self._thread is not None and self._thread.is_alive():
            try:
                with contextlib.suppress(ServiceError):  # no trial was running
                    self.submit(self._end_trial_intent("interrupted")).result(timeout_s)
            finally:  # a loop too busy to end the trial in time is stopped all the same
                self.loop.request_stop()
                self._wake_clock()
                self._thread.join(timeout_s)
        elif self._trial is not None:
            self._end_trial_now("interrupted")
        if self._supervisor is not None:
            self._finishing.put(None)
            self._supervisor.join(timeout_s)
        self.robot.disconnect()

    def add_tick_listener(self, listener: Callable[[Sample], None]) -> None:
        """Call ``listener(sample)`` on the control thread after every tick.

        Listeners must be cheap and must not block or raise (the 3D view copies
        poses into shared memory here); one that raises is logged and removed.
        Safe to call while the loop runs: the next tick sees the new listener.
        """
        self._tick_listeners = [*self._tick_listeners, listener]

    def remove_tick_listener(self, listener: Callable[[Sample], None]) -> None:
        """Stop calling ``listener`` (no-op when it is not registered)."""
        self._tick_listeners = [f for f in self._tick_listeners if f is not listener]

    @property
    def current_trial_id(self) -> int | None:
        """The running trial's id, if any."""
        trial = self._trial
        return None if trial is None else trial.trial_id

    @property
    def running(self) -> bool:
        """Whether the loop thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def trial_state(self) -> TrialState:
        """Where the trial stands: idle, armed, running, or estop (the e-stop engaged)."""
        return self._trials.state

    @property
    def alpha_shown(self) -> bool:
        """Is alpha shown on the participant's display (the newest trial's ``show_alpha``)."""
        return self._alpha_shown

    @property
    def blind(self) -> bool:
        """Is alpha hidden from the experimenter's live state (the newest trial's ``blind``,
        until :meth:`set_blind` changes it)."""
        return self._blind

    def set_blind(self, blind: bool) -> None:
        """Hide (True) or show alpha in the experimenter's live state and the 3D views.

        The study's blinding switch: it applies to the newest trial, while it runs and
        after, until the next trial is armed with its own ``blind``.
        """
        if not isinstance(blind, bool):
            raise ServiceError(f"blind must be true or false, got {blind!r}")
        self._blind = blind

    @property
    def _trial(self) -> RunningTrial[TrialSpec] | None:
        return self._trials.running

    @property
    def _armed(self) -> ArmedTrial[TrialSpec] | None:
        return self._trials.armed

    def _run_loop(self) -> None:
        raise_thread_priority()
        try:
            with self.gc_watch, hold_cpu_wakeup_latency(self.cpu_wakeup_latency_us):
                self.loop.run(before_tick=self._apply_intents, stats=self.run_stats)
        except BaseException as exc:  # the loop died: say so loudly, keep the data
            self._loop_error = exc
            log.exception("control loop stopped by an error; the arm was stopped")
            if self._trial is not None:
                self._end_trial_now("interrupted")
            raise

    # --- intents (any thread) --------------------------------------------------------

    def submit(self, intent: Callable[[], Any]) -> Future[Any]:
        """Run ``intent`` on the control thread before its next tick; its result in a Future."""
        future: Future[Any] = Future()
        if not self.running:
            future.set_exception(ServiceError("the control loop is not running"))
            return future
        self._intents.put((intent, future))
        self._wake_clock()
        return future

    def _apply_intents(self, t: float) -> None:
        intents = self._intents
        # Nearly every tick has none: empty() costs a sixth of a raised and caught Empty.
        # This thread is the only consumer, so a non-empty queue stays non-empty here.
        while not intents.empty():
            try:
                intent, future = intents.get_nowait()
            except queue.Empty:
                return
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(intent())
            except Exception as exc:
                future.set_exception(exc)

    def add_trial_end_listener(self, listener: Callable[[int, str, bool | None], None]) -> None:
        """Call ``listener(trial_id, status, grasp_success)`` once each trial is closed.

        It runs on the supervisor thread after the trial's row has its outcome
        and metrics (when the row could not be closed, with status
        ``interrupted``); an exception is logged and does not stop the others.
        """
        self._trial_end_listeners = [*self._trial_end_listeners, listener]

    @property
    def armed_spec(self) -> TrialSpec | None:
        """The armed trial's request, if a trial is armed."""
        armed = self._armed
        return None if armed is None else armed.spec

    def arm(self, spec: TrialSpec, *, owner: int | None = None, timeout_s: float = 5.0) -> None:
        """Set up ``spec``'s trial to start: its scene, its dial at its initial alpha, live.

        ``owner`` (the study's session id) is who may ``disarm`` it. Arming the
        trial already armed does nothing; arming another replaces it.
        """

        def arm_now() -> None:
            self._trials.require("arm")
            armed = self._armed
            if armed is not None and armed.spec == spec:
                armed.owner = owner
                return
            self._arm_now(spec, owner)

        self.submit(arm_now).result(timeout_s)

    def disarm(self, *, owner: int | None = None, timeout_s: float = 5.0) -> None:
        """Forget the armed trial (its pre-start record too), if ``owner`` armed it."""

        def disarm_now() -> None:
            armed = self._armed
            if armed is not None and armed.owner == owner and self._trial is None:
                self._disarm_now()

        self.submit(disarm_now).result(timeout_s)

    def dial_start_problem(self, spec: TrialSpec) -> str | None:
        """Why ``spec``'s trial cannot start because of the dial, or None when it can.

        Only an absolute dial can be off: it must read within
        ``DIAL_START_TOLERANCE`` of the trial's initial alpha.
        """
        if spec.alpha_mode != AlphaMode.DIAL or self.rehearsal:
            return None
        dial = self.hub.dial_status()
        if not dial.absolute or dial.reading is None:
            return None
        if abs(dial.reading - spec.alpha) <= DIAL_START_TOLERANCE + 1e-9:
            return None
        return (
            f"set the dial to {spec.alpha * 100:.0f} %: it reads {dial.reading * 100:.0f} % "
            f"(the trial starts within ±{DIAL_START_TOLERANCE * 100:.1f} % of it, or start it "
            "anyway as a logged deviation)"
        )

    def start_trial(
        self,
        spec: TrialSpec,
        timeout_s: float = 5.0,
        *,
        study: Mapping[str, Any] | None = None,
        override_dial: bool = False,
        with_trial: Callable[[Any, int], object] | None = None,
    ) -> int:
        """Create the trial's row, reset the scene for it and start recording; returns its id.

        ``study``: the plan's coordinates stored with the trial (session, step ...);
        ``with_trial(conn, trial_id)``: the caller's writes committed with the row.
        A dial trial whose absolute dial is not at the initial alpha is refused
        (``DialNotAtStartError``) unless ``override_dial``; the ``trial_start``
        event says where the dial was and whether it was overridden.
        """
        if self._trial is not None:
            raise ServiceError(
                f"trial {self._trial.trial_id} is still running; stop it before starting another"
            )
        if self.loop.halted:
            raise ServiceError("the emergency stop is engaged; release it first")
        fault = self.robot.fault
        if fault is not None:
            raise ServiceError(f"the robot is in fault: {fault}")
        dial_problem = self.dial_start_problem(spec)
        if dial_problem is not None and not override_dial:
            raise DialNotAtStartError(dial_problem)
        dial = self.hub.dial_status()
        trial_id = self.store.create_trial(
            spec,
            robot=self.robot.name,
            rate_hz=self.loop.config.rate_hz,
            settings=self.settings_snapshot,
            study=study,
            with_trial=with_trial,
        )

        def begin() -> tuple[int, deque[Sample]]:
            self._trials.require("start")  # before any change: a refusal changes nothing
            if self.robot.fault is not None:
                raise ServiceError(f"the robot is in fault: {self.robot.fault}")
            armed = self._armed
            if armed is None or armed.spec != spec:
                armed = self._arm_now(spec, None)
            if self.rehearsal:
                self._drive_scripted(trial_id, spec)
            recorder = self.store.recorder_for(trial_id)
            pre = armed.samples  # handed to the writer by the caller: a tick must stay short
            for t, change in armed.alpha_changes:
                self.store.add_event(
                    EventKind.ALPHA_CHANGE,
                    trial_id=trial_id,
                    t=t,
                    detail={**change, "before_start": True},
                )
            self._trials.start(
                RunningTrial(
                    trial_id, spec, self.clock.now(), missed_at_start=self.run_stats.missed_ticks
                )
            )
            self._recorder.target = recorder
            self.loop.before_start = False
            self.loop.restart_ticks()
            self._prev = None
            self._gate.open = True
            self.store.add_event(
                EventKind.TRIAL_START,
                trial_id=trial_id,
                t=self.clock.now(),
                detail={
                    "task": spec.task,
                    "goal": spec.goal,
                    "alpha_mode": spec.alpha_mode,
                    "alpha": spec.alpha,
                    "assistance": spec.assistance.columns(),
                    "armed_s": self.clock.now() - armed.armed_t,
                    "before_start_samples": len(pre),
                    "dial": {
                        "absolute": dial.absolute,
                        "reading": dial.reading,
                        "overridden": dial_problem is not None,
                    },
                },
            )
            return trial_id, pre

        try:
            trial_id, pre = self.submit(begin).result(timeout_s)
        except Exception:
            self.store.finish_trial(trial_id, "aborted", None)
            raise
        # The armed ticks, numbered up to the trial proper's tick 0 (the control thread has
        # let go of them: it records into the trial's own recorder now).
        early = self.store.recorder_for(trial_id)
        n = len(pre)
        for i, sample in enumerate(pre):
            sample.tick = i - n
            early.append(sample)
        return int(trial_id)

    def stop_trial(self, status: TrialStatus = "aborted", timeout_s: float = 5.0) -> int:
        """End the running trial with ``status``; returns its id."""
        return int(self.submit(self._end_trial_intent(status)).result(timeout_s))

    def reset_scene(self, task: str, goal: str, timeout_s: float = 5.0) -> None:
        """Put the task's object at ``goal`` and the arm at the start pose (between trials)."""
        TrialSpec(task, goal)  # validates the names

        def reset() -> None:
            if self._trial is not None:
                raise ServiceError("cannot reset the scene while a trial runs; stop it first")
            if self._armed is not None and (task, goal) != (
                self._armed.spec.task,
                self._armed.spec.goal,
            ):
                self._disarm_now()  # the armed trial's scene is gone
            self._setup_scene(task, goal)

        self.submit(reset).result(timeout_s)

    def estop(self, timeout_s: float = 2.0) -> None:
        """Engage the emergency stop: zero command from the next tick on; the trial is aborted."""
        self.loop.halted = True  # effective at the next tick even if the queue is busy

        def engage() -> None:
            self.robot.emergency_stop()  # the arm's own e-stop, where it has one
            self.store.add_event(
                EventKind.ESTOP,
                trial_id=self._trial_id(),
                t=self.clock.now(),
                detail={"engaged": True},
            )
            if self._trial is not None:
                self._end_trial_now("aborted")
            self._trials.engage_estop()

        self.submit(engage).result(timeout_s)

    def release_estop(self, timeout_s: float = 2.0) -> None:
        """Release the emergency stop (the arm stays still until a trial starts)."""

        def release() -> None:
            self.loop.halted = False
            if self._trials.state is TrialState.ESTOP:  # releasing twice is no error
                self._trials.release_estop()
            self.store.add_event(
                EventKind.ESTOP, trial_id=None, t=self.clock.now(), detail={"engaged": False}
            )

        self.submit(release).result(timeout_s)

    def clear_robot_faults(self, timeout_s: float = 2.0) -> str | None:
        """Clear the robot's faults: the experimenter's explicit action, recorded as an event.

        Returns the fault that was cleared (None if there was none). The driver clears
        them on the arm asynchronously; the panel shows the arm's state after it.
        """

        def clear() -> str | None:
            fault = self.robot.fault
            log.warning("robot faults cleared by the experimenter (fault was: %s)", fault)
            self.robot.clear_faults()
            self.store.add_event(
                EventKind.ROBOT_FAULTS_CLEARED,
                trial_id=self._trial_id(),
                t=self.clock.now(),
                detail={"fault": fault},
            )
            return fault

        result: str | None = self.submit(clear).result(timeout_s)
        return result

    # --- on the control thread ---------------------------------------------------------

    def _trial_id(self) -> int | None:
        return None if self._trial is None else self._trial.trial_id

    def _arm_now(self, spec: TrialSpec, owner: int | None) -> ArmedTrial[TrialSpec]:
        """Arm ``spec``'s trial (on the control thread): scene, alpha, dial, pre-start record."""
        self._trials.require("arm")
        self._setup_scene(spec.task, spec.goal)
        fixed = spec.alpha if spec.alpha_mode == AlphaMode.FIXED else None
        self.loop.set_alpha_mode(fixed, spec.alpha)
        assistance = spec.assistance
        self.loop.set_agency_cap(assistance.theta_max_rad if assistance.capped else None)
        self.loop.set_goal_inference(
            assistance.candidate_positions() if assistance.inferred else None,
            assistance.inference_config(),
        )
        if fixed is None:
            self.hub.reset_dial(spec.alpha)
        self._alpha_shown, self._blind = spec.show_alpha, spec.blind
        armed = ArmedTrial(
            spec,
            owner,
            self.clock.now(),
            deque(maxlen=max(1, round(PRE_START_MAX_S * self.loop.config.rate_hz))),
            [],
        )
        self._trials.arm(armed)
        self._recorder.target = armed.samples
        self._prev = None
        self.loop.before_start = True
        self._gate.open = True
        return armed

    def _disarm_now(self) -> None:
        self._trials.disarm()
        self._gate.open = False
        self.loop.before_start = False
        self._recorder.target = NullRecorder()

    def _recent_grasp_refusal(self, t: float) -> str | None:
        """Why the last grasp press was refused, if that was less than a few seconds ago."""
        refusal = self.loop.last_grasp_refusal
        if refusal is None or not 0.0 <= t - refusal[0] < GRASP_REFUSAL_SHOWN_S:
            return None
        return refusal[1]

    def _setup_scene(self, task: str, goal: str) -> None:
        self.robot.reset(task, goal)
        self._task, self._goal = task, goal
        self.loop.p_goal = goal_position(task, goal)

    def _drive_scripted(self, trial_id: int, spec: TrialSpec) -> None:
        """Let a scripted participant (seeded by the trial's id, or the factory's) drive it."""
        now = self.clock.now()
        if self._scripted_factory is not None:
            participant = self._scripted_factory(trial_id, spec, now)
        else:
            profile = ParticipantProfile(
                v_max=self.loop.config.v_max, dial=DialPolicy(initial_alpha=spec.alpha)
            )
            participant = ScriptedParticipant(
                goal_position(spec.task, spec.goal), seed=trial_id, profile=profile, start_t=now
            )
        participant.perceive(now, self.robot.read_state().p_tcp)
        self._scripted_sees = lambda s: participant.perceive(s.t, s.p_tcp, s.grasp_phase)
        self.add_tick_listener(self._scripted_sees)
        self._gate.source = participant

    def _end_trial_intent(self, status: TrialStatus) -> Callable[[], int]:
        def end() -> int:
            self._trials.require("end")
            return self._end_trial_now(status)

        return end

    def _end_trial_now(self, status: str, grasp_success: bool | None = None) -> int:
        trial = self._trials.end()
        self._gate.open = False
        self._gate.source = self.hub
        if self._scripted_sees is not None:
            self.remove_tick_listener(self._scripted_sees)
            self._scripted_sees = None
        self._recorder.target = NullRecorder()
        self.store.add_event(
            EventKind.TRIAL_END,
            trial_id=trial.trial_id,
            t=self.clock.now(),
            detail={
                "status": status,
                "grasp_success": grasp_success,
                # What the record must hold (backend.storage.record_check): the samples the
                # loop handed to the trial's recorder, and the ticks it missed meanwhile.
                "samples": trial.samples,
                "missed_ticks": self.run_stats.missed_ticks - trial.missed_at_start,
                # How much faster than the wall the loop's time ran (a rehearsal: > 1).
                "clock_speed": float(getattr(self.clock, "speed", 1.0)),
            },
        )
        self._finishing.put((trial.trial_id, status, grasp_success, self._first_close_verdict()))
        return trial.trial_id

    def _first_close_verdict(self) -> bool | None:
        """The robot's verdict after the gripper's first closing (None: unknown)."""
        try:
            return self.robot.read_state().grasp_first_close
        except RobotError:
            log.exception("could not read the first-closing verdict; it stays unknown")
            return None

    def _on_tick(self, s: Sample) -> None:
        trials = self._trials
        trial = trials.running
        if trial is not None:  # the loop recorded ``s`` into the trial's recorder
            trial.samples += 1
        for listener in self._tick_listeners:  # a snapshot: the list is replaced, not mutated
            try:
                listener(s)
            except Exception:
                log.exception("tick listener %r failed; removed", listener)
                self.remove_tick_listener(listener)
        if math.isfinite(s.input_age):
            t_read = s.t - s.input_age
            if t_read != self._last_t_read:
                self._last_t_read = t_read
                self.input_latency_s.append(s.input_age)
        times = self._tick_times
        times.append(s.t)
        if len(times) >= 250:
            span = times[-1] - times[0]
            self.loop_hz = (len(times) - 1) / span if span > 0 else math.nan
            times.clear()
        fault = self.robot.fault
        if fault is not self._robot_fault:
            self._robot_fault_changed(fault)
        if self.loop.grasp_refusals != self._grasp_refusals_seen:
            self._grasp_refusals_seen = self.loop.grasp_refusals
            refusal = self.loop.last_grasp_refusal
            self.store.add_event(
                EventKind.GRASP_REFUSED,
                trial_id=self._trial_id(),
                t=s.t,
                detail={
                    "reason": None if refusal is None else refusal[1],
                    "p_tcp": np.round(s.p_tcp, 4).tolist(),
                },
            )
        trial = trials.running  # again: a fault or a listener may have ended it
        if trial is None:
            armed = trials.armed
            prev = self._prev
            if armed is not None and prev is not None and s.alpha != prev.alpha:
                armed.note_alpha_change(s.t, prev.alpha, s.alpha)
            self._prev = s
            return
        trial.add_theta_d(s.theta_d)
        prev = self._prev
        self._prev = s
        tid = trial.trial_id
        add = self.store.add_event
        if prev is not None:
            for kind, detail in tick_events(prev, s):
                add(kind, trial_id=tid, t=s.t, detail=detail)
        if s.grasp_phase in FINISHED_PHASES:
            self._end_trial_now(TrialStatusValue.OK, s.grasp_phase == GraspPhase.SUCCEEDED)

    def _input_refused(self, t: float, reason: str) -> None:
        # The loop calls this once per run of refused reads (its source returned something
        # that is not a valid InputState); add_event only enqueues, as the tick requires.
        self.store.add_event(
            EventKind.INPUT_REJECTED,
            trial_id=self._trial_id(),
            t=t,
            detail={"client": "control loop", "count": 1, "error": reason},
        )

    def _robot_fault_changed(self, fault: str | None) -> None:
        """Record a new robot fault (or its clearing); a fault interrupts the running trial."""
        self._robot_fault = fault
        if fault is None:
            return
        log.error("robot fault: %s", fault)
        self.store.add_event(
            EventKind.ROBOT_FAULT,
            trial_id=self._trial_id(),
            t=self.clock.now(),
            detail={"reason": fault},
        )
        if self._trial is not None:
            self._end_trial_now("interrupted")

    def _lease_changed(self, old: str | None, new: str | None, reason: str) -> None:
        self.store.add_event(
            EventKind.LEASE_CHANGE,
            trial_id=self._trial_id(),
            t=self.clock.now(),
            detail={"from": old, "to": new, "reason": reason},
        )

    # --- the supervisor thread (storage work off the control thread) -------------------

    def _supervise(self) -> None:
        while True:
            item = self._finishing.get()
            if item is None:
                return
            trial_id, status, grasp_success, first_close = item
            try:
                self.store.finish_trial(
                    trial_id, status, grasp_success, grasp_success_first_close=first_close
                )
                log.info("trial %d closed: %s", trial_id, status)
            except Exception:
                log.exception(
                    "could not close trial %d; it stays 'running' and will be "
                    "marked interrupted at the next start",
                    trial_id,
                )
                # Its outcome is not stored: for the listeners (the study's runner) it was
                # interrupted, so the session can re-run it now rather than after a restart.
                status, grasp_success = "interrupted", None
            for listener in self._trial_end_listeners:
                try:
                    listener(trial_id, status, grasp_success)
                except Exception:
                    log.exception("trial end listener %r failed for trial %d", listener, trial_id)

    # --- what the panel shows ------------------------------------------------------------

    def reset_loop_health(self) -> None:
        """Start a new measurement window for ``loop_health`` (counters from now on)."""
        self.submit(self._clear_health)

    def _clear_health(self) -> None:
        stats = self.run_stats
        for series in (stats.tick_starts, stats.lateness, stats.compute_ns):
            series.clear()
        self._missed_at_reset = stats.missed_ticks
        self._missed_waiting_at_reset = stats.missed_ticks_waiting
        self.gc_watch.reset()
        self._ticks_at_reset = stats.ticks
        self.input_latency_s.clear()

    def loop_health(self) -> dict[str, Any]:
        """Timing of the loop over its newest minute: period jitter, lateness, input latency.

        Read from another thread while the loop appends; the copies are taken first.
        """
        stats = self.run_stats
        latency_ms = np.array(list(self.input_latency_s)) * 1e3
        # The loop counts a miss, then whether it was waiting: read in the other order, so
        # that waiting never exceeds missed in what is shown.
        waiting = stats.missed_ticks_waiting
        missed = stats.missed_ticks
        return {
            "rate_hz_target": self.loop.config.rate_hz,
            "window_ticks": len(stats.tick_starts),
            "ticks_total": stats.ticks,
            "missed_ticks_total": missed,
            "missed_ticks_waiting_total": waiting,
            "ticks_since_reset": stats.ticks - self._ticks_at_reset,
            "missed_ticks_since_reset": missed - self._missed_at_reset,
            "missed_ticks_waiting_since_reset": waiting - self._missed_waiting_at_reset,
            **stats.timing_figures(self.loop.config.period_s),
            "input_receipt_to_use_ms": percentiles(latency_ms, 50, 99, with_max=True),
            "garbage_collections": self.gc_watch.figures(),
        }

    def snapshot(self) -> dict[str, Any]:
        """The live state for the experimenter panel (JSON-ready)."""
        s = self.loop.latest
        trial = self._trial
        armed = self._armed
        out: dict[str, Any] = {
            "state": "estop" if self.loop.halted else ("running" if trial else "idle"),
            "loop_running": self.running,
            "loop_hz": _finite(self.loop_hz),
            "task": self._task,
            "goal": self._goal,
            "trial": None
            if trial is None
            else {
                "id": trial.trial_id,
                "task": trial.spec.task,
                "goal": trial.spec.goal,
                "alpha_mode": trial.spec.alpha_mode,
                "show_alpha": trial.spec.show_alpha,
                "elapsed_s": self.clock.now() - trial.started_t,
                "theta_d_mean_rad": trial.theta_d_mean_rad,
                "assistance": trial.spec.assistance.columns(),
            },
            "driver": self.hub.driver,
            "estop": self.loop.halted,
            "alpha": self.loop.alpha,
            "alpha_blinded": self.blind,
            "rehearsal": self.rehearsal,
            "armed": None if armed is None else self._armed_out(armed),
            "dial": self._dial_out(),
            "robot": self.robot.name,
            "robot_fault": self.robot.fault,
        }
        if s is not None:
            goal_distance = float(np.linalg.norm(self.loop.p_goal - s.p_tcp))
            out.update(
                t=s.t,
                alpha=s.alpha,
                p_tcp=np.round(s.p_tcp, 5).tolist(),
                p_goal=np.round(self.loop.p_goal, 5).tolist(),
                a_user=np.round(s.a_user, 5).tolist(),
                a_robot=np.round(s.a_robot, 5).tolist(),
                a_out=np.round(s.a_out, 5).tolist(),
                theta_d_rad=_finite(s.theta_d),
                input_age_s=_finite(s.input_age),
                stale_input=s.stale_input,
                speed_limited=s.speed_limited,
                workspace_limited=s.workspace_limited,
                goal_limited=s.goal_limited,
                grasp_phase=s.grasp_phase,
                gripper_opening_m=s.gripper_opening,
                goal_distance_m=goal_distance,
                at_goal=goal_distance <= self.loop.config.goal_tol,
                grasp_refused=self._recent_grasp_refusal(s.t),
                alpha_used=s.alpha if s.alpha_used is None else s.alpha_used,
                alpha_capped=s.alpha_capped,
                # Goal inference's belief: the experimenter's view only (the participant's
                # display is built elsewhere and never shows it).
                goal_posterior=[round(p, 4) for p in s.goal_posterior],
                goal_inferred=s.goal_inferred,
            )
        if self.blind:  # every figure alpha could be read from, not alpha alone
            out.update(dict.fromkeys(BLINDED_LIVE_FIELDS))
            out["dial"].update(alpha=None, reading=None)
            if out["armed"] is not None:
                out["armed"]["alpha_initial"] = None
            if out["trial"] is not None:
                out["trial"]["theta_d_mean_rad"] = None
        return out

    def _armed_out(self, armed: ArmedTrial[TrialSpec]) -> dict[str, Any]:
        spec = armed.spec
        return {
            "task": spec.task,
            "goal": spec.goal,
            "alpha_mode": spec.alpha_mode,
            "alpha_initial": spec.alpha,
            "armed_s": self.clock.now() - armed.armed_t,
            "start_problem": self.dial_start_problem(spec),
        }

    def _dial_out(self) -> dict[str, Any]:
        """The dial for the panel and the driving page (which resets a relative dial by it)."""
        dial = self.hub.dial_status()
        return {
            "epoch": dial.epoch,
            "alpha": dial.alpha,
            "absolute": dial.absolute,
            "reading": dial.reading,
            "tolerance": DIAL_START_TOLERANCE,
        }


#: How long the panel shows that a grasp was refused (s of loop time).
GRASP_REFUSAL_SHOWN_S = 3.0


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _no_wake() -> None:
    """The wake of a clock that does not idle: nothing to do."""


def wait_until(predicate: Callable[[], bool], timeout_s: float, poll_s: float = 0.01) -> bool:
    """Poll ``predicate`` until it is true or ``timeout_s`` passes; return its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return predicate()
