"""The control loop in a process of its own: the service's side of it.

In one interpreter the web server's work (parsing a large body, an export, a
burst of panel pages) holds the GIL the 500 Hz loop needs, and the loop misses
ticks. :class:`ControlProcess` has the public surface of
:class:`~backend.control.service.ControlService` that the runtime, the study
service and the API use, and runs the real service, the robot driver and the
3D views in a child process (:mod:`backend.control.child`):

- the input hub stays here (the pages' WebSockets and the server devices feed
  it); every change of it (an input, a lease, a dial) is sent to the child's
  mirror, which the control thread reads without waiting;
- calls (arm, start, stop, e-stop, reset, ...) are messages, applied by the
  child's control thread before its next tick; an e-stop halts the loop as
  soon as the child's receiver thread reads it, before it is answered;
- samples and events come back in batches and go to the database's writer
  here; the trial rows are created and closed here (the study's own writes
  commit with the trial's row, as in one process); the live state comes back
  every ``child.SNAPSHOT_PERIOD_S`` and after each call, so ``snapshot`` reads
  memory only.

A control process that dies is noticed at once (its pipe closes): the trial
that was running is closed as interrupted (the study's runner hears of it like
of any interrupted trial), a ``robot_fault`` event says why, the live state
says the loop is not running, and a new control process is started, which
connects the robot afresh and holds the arm still. On the twin the arm is
stopped with its process; a real arm stops as its driver's link drops.

A control process that is alive but hung (it has sent nothing, or its loop has
not ticked, for ``HUNG_AFTER_S``) is killed, and then handled as a dead one: a
loop stuck in a driver call commands nothing, and a participant must not go on
driving an arm that no longer listens. The watch counts only time in which this
process could itself read the pipe: when this side was held up (a long parse
holding its GIL), the wait starts again.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import math
import multiprocessing
import os
import queue
import threading
import time
from collections.abc import Callable, Mapping
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from typing import TYPE_CHECKING, Any

from backend.control.child import (
    STUDY_TOKEN,
    ControlConfig,
    make_clock,
    portable_error,
    run_control_process,
)
from backend.control.errors import ServiceError
from backend.control.loop import LoopConfig
from backend.control.trial_state import TrialState
from backend.inputs.hub import InputHub
from backend.inputs.state import InputState
from backend.vocabulary import EventKind

if TYPE_CHECKING:
    from backend.config import Settings
    from backend.control.service import TrialSpec, TrialStatus
    from backend.storage.recorder import Recorder
    from backend.storage.store import DatabaseTrialStore

log = logging.getLogger(__name__)

#: How long the child has to report itself ready (imports, the robot, the views).
START_TIMEOUT_S = 90.0
#: Beyond a call's own timeout: the pipe's round trip on a loaded machine.
CALL_MARGIN_S = 2.0
#: Waited before a dead control process is started again (s).
RESTART_DELAY_S = 0.5
#: A running control process that sends nothing, or whose loop does not tick, for this long
#: (s) is hung, and is killed (about 1,500 missed ticks: far beyond a pause of the machine).
HUNG_AFTER_S = 3.0
#: How often the watch looks (s); a look this much later than due means this side was held
#: up, and the watch starts its wait again.
HUNG_CHECK_S = 0.1
HUNG_CHECK_LATE_S = 0.5


class ForwardingHub(InputHub):
    """The input hub, sending its state to the control process after every change."""

    def __init__(self, now: Callable[[], float]) -> None:
        super().__init__(now)
        self.sink: Callable[[tuple[Any, ...]], None] | None = None
        self.add_lease_listener(self._lease)

    def state(self) -> tuple[Any, ...]:
        with self._lock:
            return (
                "hub",
                self._driver,
                self._latest,
                self._latest_received,
                self._dial_absolute,
                self._dial_reading,
            )

    def _forward(self) -> None:
        sink = self.sink
        if sink is not None:
            sink(self.state())

    def _lease(self, old: str | None, new: str | None, reason: str) -> None:
        sink = self.sink
        if sink is not None:
            sink(("lease", old, new, reason))

    def connect(self, client: str) -> bool:
        out = super().connect(client)
        self._forward()
        return out

    def disconnect(self, client: str) -> None:
        super().disconnect(client)
        self._forward()

    def claim(self, client: str, *, force: bool = False) -> bool:
        out = super().claim(client, force=force)
        self._forward()
        return out

    def release(self, client: str) -> None:
        super().release(client)
        self._forward()

    def put(
        self, client: str, fields: Mapping[str, Any], *, t_read: float | None = None
    ) -> InputState:
        out = super().put(client, fields, t_read=t_read)
        self._forward()
        return out

    def drop_input(self, client: str) -> None:
        super().drop_input(client)
        self._forward()

    def reset_dial(self, alpha: float) -> int:
        out = super().reset_dial(alpha)
        self._forward()
        return out


@dataclass(frozen=True)
class RobotInfo:
    """The child's robot, as the service's side needs to know it."""

    name: str


@dataclass(frozen=True)
class LoopInfo:
    """The child's loop settings."""

    config: LoopConfig


class ViewProxy:
    """The child's 3D views: their ports and figures."""

    def __init__(self, owner: ControlProcess) -> None:
        self._owner = owner

    @property
    def participant_port(self) -> int | None:
        return self._owner.viser_port

    @property
    def experimenter_port(self) -> int | None:
        return self._owner.viser_experimenter_port

    def stats(self) -> dict[str, Any] | None:
        try:
            stats: dict[str, Any] | None = self._owner.call("view_stats", timeout_s=1.0)
        except ServiceError:
            return None
        return stats

    def stop(self) -> None:
        """The views stop with the control process."""


class _Child:
    """One control process and its pipe."""

    def __init__(self, process: BaseProcess, conn: Connection) -> None:
        self.process = process
        self.conn = conn
        self.send_lock = threading.Lock()
        self.pending: dict[int, Future[Any]] = {}
        self.ready: Future[dict[str, Any]] = Future()
        self.bye = threading.Event()
        #: Set once its pipe's reader has ended (a goodbye, or its death): nothing to watch.
        self.ended = threading.Event()
        #: Monotonic time of the last message from it, and of the last sign its loop ticked
        #: (a newer loop time in the live state, or a loop that says it is not running).
        self.heard_at = time.monotonic()
        self.ticked_at = self.heard_at
        self.loop_t: float | None = None
        #: Why the watch killed it (None: it was not killed for hanging).
        self.hung: str | None = None

    def progress(self, snapshot: Mapping[str, Any]) -> None:
        """Note the loop's progress from a live state the process sent."""
        t = snapshot.get("t")
        if t != self.loop_t or not snapshot.get("loop_running", True):
            self.loop_t = t
            self.ticked_at = time.monotonic()


class ControlProcess:
    """``ControlService``'s surface, with the service itself in a child process."""

    def __init__(
        self,
        settings: Settings,
        store: DatabaseTrialStore,
        *,
        hub: ForwardingHub | None = None,
    ) -> None:
        self.settings = settings
        self.store = store
        self.clock = make_clock(settings)
        self.hub = hub if hub is not None else ForwardingHub(self.clock.now)
        self.rehearsal = settings.rehearsal
        self.robot = RobotInfo(settings.robot)
        self.loop = LoopInfo(LoopConfig(rate_hz=settings.control_rate_hz or 500.0))
        self.view = ViewProxy(self)
        self.viser_port: int | None = None
        self.viser_experimenter_port: int | None = None
        #: Started control processes (1 + restarts), and why the last one ended.
        self.starts = 0
        self.last_exit: str | None = None
        self._ids = itertools.count(1)
        self._child: _Child | None = None
        self._lock = threading.Lock()
        #: Held while a control process starts: shutdown waits for a restart under way.
        self._spawn_lock = threading.Lock()
        self._closing = False
        self._snapshot: dict[str, Any] = {}
        self._trial_end_listeners: list[Callable[[int, str, bool | None], None]] = []
        self._restart_listeners: list[Callable[[], None]] = []
        #: Trials whose rows were created and not closed yet (the child's).
        self._open_trials: set[int] = set()
        self._recorders: dict[int, Recorder] = {}
        self._study: dict[int, tuple[Mapping[str, Any] | None, Callable[[Any, int], object]]] = {}
        #: Trial ends, told to the listeners in order on a thread of their own: a listener
        #: may call the control process, whose answer the receiver thread must be free to read.
        self._ends: queue.SimpleQueue[tuple[int, str, bool | None]] = queue.SimpleQueue()
        threading.Thread(target=self._tell_ends, name="control-trial-ends", daemon=True).start()

    # --- life cycle ------------------------------------------------------------------

    def start(self) -> None:
        """Start the control process and wait until its loop runs and its views listen."""
        self.hub.sink = self._send_hub
        with self._spawn_lock:
            self._spawn()

    def _spawn(self) -> None:
        ctx = multiprocessing.get_context("spawn")
        conn, child_conn = ctx.Pipe(duplex=True)
        cfg = ControlConfig(self.settings, self.clock._t0, os.getpid())
        # Not a daemon: it starts the view process of its own.
        process = ctx.Process(
            target=run_control_process, args=(child_conn, cfg), name="soalab-control"
        )
        process.start()
        child_conn.close()
        child = _Child(process, conn)
        with self._lock:
            self._child = child
        threading.Thread(
            target=self._receive, args=(child,), name="control-receiver", daemon=True
        ).start()
        self._send(child, self.hub.state())
        try:
            info = child.ready.result(START_TIMEOUT_S)
        except (FutureTimeout, Exception) as exc:
            process.kill()
            process.join(5.0)
            raise ServiceError(f"the control process did not start: {exc}") from exc
        threading.Thread(
            target=self._watch, args=(child,), name="control-watch", daemon=True
        ).start()
        self.starts += 1
        self.robot = RobotInfo(info["robot"])
        self.loop = LoopInfo(info["config"])
        self.viser_port = info["viser_port"]
        self.viser_experimenter_port = info["viser_experimenter_port"]
        self._snapshot = info["snapshot"]
        log.info(
            "control process %d running (robot %s at %.0f Hz)",
            info["pid"],
            info["robot"],
            info["rate_hz"],
        )

    def shutdown(self, timeout_s: float = 10.0) -> None:
        """End a running trial as interrupted, stop the loop, the arm and the views."""
        self._closing = True
        with self._spawn_lock:  # a restart under way finishes first
            child = self._child
        if child is not None:
            self._stop_child(child, timeout_s)
        self.hub.sink = None

    def _stop_child(self, child: _Child, timeout_s: float) -> None:
        if child.process.is_alive() and not child.bye.is_set():
            with contextlib.suppress(OSError, ValueError):
                self._send(child, ("shutdown",))
            deadline = time.monotonic() + timeout_s + 5.0
            while (
                not child.bye.is_set() and child.process.is_alive() and time.monotonic() < deadline
            ):
                child.bye.wait(0.1)
        child.process.join(timeout_s)
        if child.process.is_alive():
            child.process.kill()
            child.process.join(5.0)

    @property
    def pid(self) -> int | None:
        """The control process's id (None: none runs)."""
        child = self._child
        return None if child is None else child.process.pid

    def add_restart_listener(self, listener: Callable[[], None]) -> None:
        """Call ``listener()`` after a new control process replaced one that died."""
        self._restart_listeners.append(listener)

    # --- the pipe --------------------------------------------------------------------

    def _send(self, child: _Child, item: tuple[Any, ...]) -> None:
        with child.send_lock:
            child.conn.send([item])

    def _send_hub(self, item: tuple[Any, ...]) -> None:
        child = self._child
        if child is None or child.bye.is_set():
            return
        with contextlib.suppress(OSError, ValueError):
            self._send(child, item)

    def call(self, name: str, *args: Any, timeout_s: float = 5.0, **kwargs: Any) -> Any:
        """Call the child's service ``name(*args, **kwargs)``; its result or its error."""
        child = self._child
        if child is None or child.bye.is_set():
            raise ServiceError("the control loop is not running")
        req = next(self._ids)
        future: Future[Any] = Future()
        child.pending[req] = future
        kind = "estop" if name == "estop" else "call"
        try:
            self._send(child, (kind, req, name, args, kwargs))
        except (OSError, ValueError) as exc:
            child.pending.pop(req, None)
            raise ServiceError("the control loop is not running") from exc
        try:
            return future.result(timeout_s + CALL_MARGIN_S)
        except FutureTimeout as exc:
            child.pending.pop(req, None)
            raise ServiceError(f"the control process did not answer {name} in time") from exc

    def _watch(self, child: _Child) -> None:
        """Kill ``child`` if it hangs (see the module's docstring); return when it ends."""
        looked = time.monotonic()
        while not child.ended.wait(HUNG_CHECK_S):
            now = time.monotonic()
            if self._closing:
                return
            if now - looked > HUNG_CHECK_LATE_S:
                # This side was held up: the pipe may hold news that could not be read yet.
                child.heard_at = child.ticked_at = now
            looked = now
            silent_s, still_s = now - child.heard_at, now - child.ticked_at
            if max(silent_s, still_s) < HUNG_AFTER_S:
                continue
            child.hung = (
                f"it sent nothing for {silent_s:.1f} s"
                if silent_s >= HUNG_AFTER_S
                else f"its loop did not tick for {still_s:.1f} s"
            )
            log.error("the control process is hung (%s); killing it", child.hung)
            with contextlib.suppress(Exception):
                child.process.kill()
            return

    def _receive(self, child: _Child) -> None:
        try:
            while True:
                try:
                    batch = child.conn.recv()
                except (EOFError, OSError):
                    break
                except Exception:  # a message that cannot be read: the rest still can
                    log.exception("a message from the control process could not be read")
                    continue
                child.heard_at = time.monotonic()
                for msg in batch:
                    try:
                        self._handle(child, msg)
                    except Exception:
                        log.exception("a message from the control process failed: %r", msg[0])
                if child.bye.is_set():
                    break
        finally:
            self._child_ended(child)

    def _handle(self, child: _Child, msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if kind == "sample":
            _, trial_id, sample = msg
            recorder = self._recorders.get(trial_id)
            if recorder is None:
                recorder = self._recorders[trial_id] = self.store.recorder_for(trial_id)
            recorder.append(sample)
        elif kind == "event":
            _, event_kind, trial_id, t, detail = msg
            self.store.add_event(event_kind, trial_id=trial_id, t=t, detail=detail)
        elif kind == "snapshot":
            self._snapshot = msg[1]
            child.progress(msg[1])
        elif kind == "reply":
            _, req, ok, value, snapshot = msg
            self._snapshot = snapshot
            child.progress(snapshot)
            future = child.pending.pop(req, None)
            if future is not None:
                if ok:
                    future.set_result(value)
                else:
                    future.set_exception(value)
        elif kind == "store_call":
            threading.Thread(target=self._store_call, args=(child, *msg[1:]), daemon=True).start()
        elif kind == "trial_end":
            _, trial_id, status, success = msg
            self._trial_ended(trial_id, status, success)
        elif kind == "reset_dial":
            InputHub.reset_dial(self.hub, msg[1])  # the child's hub has it already
        elif kind == "ready":
            child.ready.set_result(msg[1])
        elif kind == "bye":
            child.bye.set()

    def _store_call(
        self, child: _Child, req: int, name: str, args: tuple[Any, ...], kwargs: dict[str, Any]
    ) -> None:
        try:
            if name == "create_trial":
                study = kwargs.get("study")
                with_trial = None
                if study is not None and STUDY_TOKEN in study:
                    study, with_trial = self._study.pop(int(study[STUDY_TOKEN]))
                kwargs = {**kwargs, "study": study, "with_trial": with_trial}
                value: Any = self.store.create_trial(*args, **kwargs)
                self._open_trials.add(int(value))
            elif name == "finish_trial":
                self.store.finish_trial(*args, **kwargs)
                value = None
            else:
                raise ServiceError(f"no storage call {name!r}")
            reply: tuple[Any, ...] = ("store_reply", req, True, value)
        except Exception as exc:
            reply = ("store_reply", req, False, portable_error(exc))
        with contextlib.suppress(OSError, ValueError):
            self._send(child, reply)

    def _trial_ended(self, trial_id: int, status: str, success: bool | None) -> None:
        self._open_trials.discard(trial_id)
        self._recorders.pop(trial_id, None)
        self._ends.put((trial_id, status, success))

    def _tell_ends(self) -> None:
        while True:
            trial_id, status, success = self._ends.get()
            for listener in self._trial_end_listeners:
                try:
                    listener(trial_id, status, success)
                except Exception:
                    log.exception("trial end listener %r failed for trial %d", listener, trial_id)

    def _child_ended(self, child: _Child) -> None:
        child.ended.set()
        child.process.join(2.0 if child.bye.is_set() else 0.5)
        code = child.process.exitcode
        for future in list(child.pending.values()):
            future.set_exception(ServiceError("the control process stopped"))
        child.pending.clear()
        if not child.ready.done():
            child.ready.set_exception(ServiceError(f"the control process exited ({code})"))
        if child.bye.is_set() or self._closing:
            return
        with contextlib.suppress(Exception):
            child.process.kill()
        reason = (
            f"the control process stopped (exit code {code}); the arm was stopped"
            if child.hung is None
            else f"the control process hung ({child.hung}) and was stopped; the arm was stopped"
        )
        self.last_exit = reason
        log.error("%s; starting a new one", reason)
        self._snapshot = {
            **self._snapshot,
            "state": "idle",
            "loop_running": False,
            "trial": None,
            "control_process": self._process_state(),
        }
        for trial_id in sorted(self._open_trials):
            self.store.add_event(
                EventKind.ROBOT_FAULT,
                trial_id=trial_id,
                t=self.clock.now(),
                detail={"reason": reason},
            )
            try:
                self.store.finish_trial(trial_id, "interrupted", None)
            except Exception:
                log.exception("could not close trial %d as interrupted", trial_id)
            self._trial_ended(trial_id, "interrupted", None)
        threading.Thread(target=self._restart, name="control-restart", daemon=True).start()

    def _restart(self) -> None:
        delay = RESTART_DELAY_S
        while not self._closing:
            time.sleep(delay)
            try:
                with self._spawn_lock:
                    if self._closing:
                        return
                    self._spawn()
            except ServiceError:
                log.exception("the control process could not be restarted; trying again")
                delay = min(10.0, delay * 2)
                continue
            for listener in self._restart_listeners:
                try:
                    listener()
                except Exception:
                    log.exception("restart listener %r failed", listener)
            return

    def _process_state(self) -> dict[str, Any]:
        return {"pid": self.pid, "starts": self.starts, "last_exit": self.last_exit}

    # --- ControlService's surface ---------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        """The live state (the child's newest; memory only, never waits)."""
        out = dict(self._snapshot)
        out["control_process"] = self._process_state()
        child = self._child
        if child is None or child.bye.is_set() or not child.process.is_alive():
            out["loop_running"] = False
        return out

    @property
    def loop_hz(self) -> float:
        """The loop's measured rate (the newest live state; NaN: not known)."""
        hz = self._snapshot.get("loop_hz")
        return float(hz) if hz is not None and self.running else math.nan

    def loop_health(self) -> dict[str, Any]:
        health: dict[str, Any] = self.call("loop_health")
        return health

    def reset_loop_health(self) -> None:
        self.call("reset_loop_health")

    def estop(self, timeout_s: float = 2.0) -> None:
        self.call("estop", timeout_s, timeout_s=timeout_s)

    def release_estop(self, timeout_s: float = 2.0) -> None:
        self.call("release_estop", timeout_s, timeout_s=timeout_s)

    def clear_robot_faults(self, timeout_s: float = 2.0) -> str | None:
        cleared: str | None = self.call("clear_robot_faults", timeout_s, timeout_s=timeout_s)
        return cleared

    def reset_scene(self, task: str, goal: str, timeout_s: float = 5.0) -> None:
        self.call("reset_scene", task, goal, timeout_s, timeout_s=timeout_s)

    def start_trial(
        self,
        spec: TrialSpec,
        timeout_s: float = 5.0,
        *,
        study: Mapping[str, Any] | None = None,
        override_dial: bool = False,
        with_trial: Callable[[Any, int], object] | None = None,
    ) -> int:
        token: int | None = None
        if with_trial is not None:
            token = next(self._ids)
            self._study[token] = (study, with_trial)
            study = {STUDY_TOKEN: token}
        try:
            trial_id: int = self.call(
                "start_trial",
                spec,
                timeout_s,
                study=study,
                override_dial=override_dial,
                timeout_s=timeout_s + 5.0,
            )
        finally:
            if token is not None:
                self._study.pop(token, None)
        return trial_id

    def stop_trial(self, status: TrialStatus = "aborted", timeout_s: float = 5.0) -> int:
        trial_id: int = self.call("stop_trial", status, timeout_s, timeout_s=timeout_s + 5.0)
        return trial_id

    def arm(self, spec: TrialSpec, *, owner: int | None = None, timeout_s: float = 5.0) -> None:
        self.call("arm", spec, owner=owner, timeout_s=timeout_s)

    def disarm(self, *, owner: int | None = None, timeout_s: float = 5.0) -> None:
        self.call("disarm", owner=owner, timeout_s=timeout_s)

    def dial_start_problem(self, spec: TrialSpec) -> str | None:
        problem: str | None = self.call("dial_start_problem", spec)
        return problem

    def set_blind(self, blind: bool) -> None:
        self.call("set_blind", blind)

    def add_trial_end_listener(self, listener: Callable[[int, str, bool | None], None]) -> None:
        self._trial_end_listeners = [*self._trial_end_listeners, listener]

    def _read(self, name: str, default: Any) -> Any:
        try:
            return self.call(name)
        except ServiceError:
            return default

    @property
    def current_trial_id(self) -> int | None:
        value: int | None = self._read("current_trial_id", None)
        return value

    @property
    def armed_spec(self) -> TrialSpec | None:
        value: TrialSpec | None = self._read("armed_spec", None)
        return value

    @property
    def alpha_shown(self) -> bool:
        return bool(self._read("alpha_shown", True))

    @property
    def blind(self) -> bool:
        return bool(self._read("blind", False))

    @property
    def trial_state(self) -> TrialState:
        value: TrialState = self.call("trial_state")
        return value

    @property
    def running(self) -> bool:
        child = self._child
        return child is not None and not child.bye.is_set() and child.process.is_alive()
