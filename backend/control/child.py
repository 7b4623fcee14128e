"""The control process: the robot, the control loop and the 3D views, apart from the web side.

Started by :class:`backend.control.process.ControlProcess` (``spawn``), it owns
the robot driver, a :class:`~backend.control.service.ControlService` and the
view process it feeds, exactly as the in-process service does. What crosses
its pipe to the service:

- in: the input hub's state (a mirror of the parent's ``InputHub``: the driver,
  the newest input and the dial), lease changes, and calls on the service (arm,
  start, stop, e-stop, ...), each answered with its result;
- out: samples and events (the storage calls of :class:`ShippingStore`), the
  creation and closing of trial rows (answered by the parent, which owns the
  database), the end of each trial, and the live state every ``SNAPSHOT_PERIOD_S``.

The control thread never touches the pipe: it appends to an outbox that a
sender thread drains, and reads the input the receiver thread last mirrored.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import os
import pickle
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from concurrent.futures import Future
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING, Any

from backend.control.loop import RealTimeClock
from backend.control.realtime import raise_service_priority
from backend.control.sample import Sample
from backend.inputs.hub import InputHub
from backend.inputs.state import InputState

if TYPE_CHECKING:
    from backend.config import Settings
    from backend.control.service import ControlService, TrialSpec

log = logging.getLogger(__name__)

#: How often the live state is sent to the parent (s).
SNAPSHOT_PERIOD_S = 0.02
#: Calls answered on the receiver thread itself: they read memory and never wait.
INLINE_CALLS = frozenset(
    {
        "snapshot",
        "loop_health",
        "dial_start_problem",
        "current_trial_id",
        "armed_spec",
        "alpha_shown",
        "blind",
        "trial_state",
        "running",
        "set_blind",
    }
)
#: The key of ``study`` that names the parent's study coordinates (see ``ShippingStore``).
STUDY_TOKEN = "__control_process_token__"


@dataclass(frozen=True)
class ControlConfig:
    """What the control process needs from the parent (picklable)."""

    settings: Settings
    #: The parent clock's origin (``time.perf_counter``: one counter for every process).
    clock_t0: float
    parent_pid: int


class SharedClock(RealTimeClock):
    """A ``RealTimeClock`` reading the same time as the parent's (same origin, same speed)."""

    def __init__(self, t0: float, *, spin_s: float = 0.0003, speed: float = 1.0) -> None:
        super().__init__(spin_s=spin_s, speed=speed)
        self._t0 = t0


def make_clock(settings: Settings, t0: float | None = None) -> RealTimeClock:
    """The loop's clock for ``settings`` (a rehearsal's is sped up and only sleeps)."""
    if settings.rehearsal_speed > 1.0:
        clock = RealTimeClock(speed=settings.rehearsal_speed, spin_s=0.0)
    else:
        clock = RealTimeClock()
    if t0 is not None:
        return SharedClock(t0, spin_s=clock.spin_s, speed=clock.speed)
    return clock


def portable_error(exc: BaseException) -> BaseException:
    """``exc`` as it can cross the pipe: itself when it pickles back, else its nearest
    well-known class with its message (a ``ServiceError`` stays one, so the API still
    answers 409)."""
    from backend.control.errors import DialNotAtStartError, ServiceError  # noqa: PLC0415
    from backend.robots.base import RobotError  # noqa: PLC0415

    try:
        pickle.loads(pickle.dumps(exc))
    except Exception:
        for kind in (DialNotAtStartError, ServiceError, RobotError, ValueError, RuntimeError):
            if isinstance(exc, kind):
                return kind(str(exc))
        return RuntimeError(f"{type(exc).__name__}: {exc}")
    return exc


class Outbox:
    """Messages for the parent: appended by any thread (never waits), sent by one."""

    def __init__(self) -> None:
        self._items: deque[tuple[Any, ...]] = deque()
        self._wake = threading.Event()

    def put(self, item: tuple[Any, ...]) -> None:
        self._items.append(item)
        self._wake.set()

    def drain(self, timeout_s: float) -> list[tuple[Any, ...]]:
        """Everything queued, waiting up to ``timeout_s`` for the first item."""
        if not self._items:
            self._wake.wait(timeout_s)
        self._wake.clear()
        out = []
        while self._items:
            out.append(self._items.popleft())
        return out


class _ShippingRecorder:
    def __init__(self, trial_id: int, outbox: Outbox) -> None:
        self.trial_id = trial_id
        self._outbox = outbox

    def append(self, sample: Sample) -> None:
        self._outbox.put(("sample", self.trial_id, sample))


class ShippingStore:
    """The service's ``TrialStore`` in the control process: every row goes to the parent.

    Samples and events are queued (never a wait on the control thread); creating
    and closing a trial's row are calls answered by the parent (on the caller's
    thread or the supervisor's, never the control thread's).
    """

    def __init__(self, outbox: Outbox, call_parent: Callable[..., Any]) -> None:
        self._outbox = outbox
        self._call = call_parent

    def create_trial(
        self,
        spec: TrialSpec,
        *,
        robot: str,
        rate_hz: float,
        settings: dict[str, Any],
        study: Mapping[str, Any] | None = None,
        with_trial: Callable[[Any, int], object] | None = None,
    ) -> int:
        if with_trial is not None:
            raise ValueError("with_trial runs in the parent: pass its token in study")
        return int(
            self._call(
                "create_trial", spec, robot=robot, rate_hz=rate_hz, settings=settings, study=study
            )
        )

    def recorder_for(self, trial_id: int) -> _ShippingRecorder:
        return _ShippingRecorder(trial_id, self._outbox)

    def add_event(
        self, kind: str, *, trial_id: int | None, t: float | None, detail: dict[str, Any]
    ) -> None:
        self._outbox.put(("event", str(kind), trial_id, t, detail))

    def finish_trial(
        self,
        trial_id: int,
        status: str,
        grasp_success: bool | None,
        *,
        grasp_success_first_close: bool | None = None,
    ) -> None:
        self._call(
            "finish_trial",
            trial_id,
            status,
            grasp_success,
            grasp_success_first_close=grasp_success_first_close,
        )


class MirrorHub(InputHub):
    """The parent's input hub as seen here: its state is set from the pipe.

    The control service reads it as it reads the hub in one process; a dial
    reset (arming a trial) is applied here and sent on to the parent's hub.
    """

    def __init__(self, now: Callable[[], float], outbox: Outbox) -> None:
        super().__init__(now)
        self._outbox = outbox

    def mirror(
        self,
        driver: str | None,
        latest: InputState | None,
        received: float,
        absolute: bool | None,
        reading: float | None,
    ) -> None:
        """Take the parent hub's state (the receiver thread)."""
        with self._lock:
            self._driver = driver
            self._latest = latest
            self._latest_received = received
            self._dial_absolute, self._dial_reading = absolute, reading

    def lease_changed(self, old: str | None, new: str | None, reason: str) -> None:
        """The parent's lease changed: tell this process's listeners (the service)."""
        for listener in self._lease_listeners:
            listener(old, new, reason)

    def reset_dial(self, alpha: float) -> int:
        epoch = super().reset_dial(alpha)
        self._outbox.put(("reset_dial", float(alpha)))
        return epoch


class _Child:
    """The control process's threads around its service."""

    def __init__(self, conn: Connection, cfg: ControlConfig) -> None:
        self.conn = conn
        self.cfg = cfg
        self.outbox = Outbox()
        self._ids = itertools.count(1)
        self._pending: dict[int, Future[Any]] = {}
        self._pending_lock = threading.Lock()
        self._parent_gone = False
        self._send_lock = threading.Lock()
        self._stopping = threading.Event()
        self.service: ControlService | None = None
        self.hub: MirrorHub | None = None
        self.view: Any = None

    # -- to the parent -------------------------------------------------------------

    def send(self, item: tuple[Any, ...]) -> None:
        with self._send_lock:
            self.conn.send([item])

    def call_parent(self, name: str, *args: Any, **kwargs: Any) -> Any:
        req = next(self._ids)
        future: Future[Any] = Future()
        with self._pending_lock:
            if self._parent_gone:
                raise ConnectionError("the service is gone")
            self._pending[req] = future
        self.outbox.put(("store_call", req, name, args, kwargs))  # after the rows queued so far
        return future.result(timeout=120.0)

    def _fail_pending(self) -> None:
        """The parent is gone: no storage call will be answered."""
        with self._pending_lock:
            self._parent_gone = True
            pending, self._pending = self._pending, {}
        for future in pending.values():
            future.set_exception(ConnectionError("the service is gone"))

    def sender(self) -> None:
        while not self._stopping.is_set():
            items = self.outbox.drain(0.1)
            if items:
                try:
                    with self._send_lock:
                        self.conn.send(items)
                except (OSError, ValueError):
                    self._fail_pending()
                    return
                except Exception:  # a message that does not pickle: the batch is lost, not the rest
                    log.exception(
                        "dropped %d messages for the service: they do not pickle", len(items)
                    )

    def snapshots(self) -> None:
        service = self.service
        assert service is not None
        while not self._stopping.wait(SNAPSHOT_PERIOD_S):
            try:
                self.outbox.put(("snapshot", service.snapshot()))
            except Exception:
                log.exception("the live state could not be read")

    # -- from the parent -----------------------------------------------------------

    def answer(self, req: int, name: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> None:
        service = self.service
        assert service is not None
        try:
            if name == "view_stats":
                result = None if self.view is None else self.view.stats()
            else:
                attr = getattr(service, name)
                result = attr(*args, **kwargs) if callable(attr) else attr
            reply: tuple[Any, ...] = ("reply", req, True, result, service.snapshot())
        except Exception as exc:
            reply = ("reply", req, False, portable_error(exc), service.snapshot())
        with contextlib.suppress(OSError, ValueError):
            self.send(reply)

    def _settle(self, msg: tuple[Any, ...]) -> None:
        """Answer the pending storage call a ``("store_reply", req, ok, value)`` is for."""
        _, req, ok, value = msg
        with self._pending_lock:
            future = self._pending.pop(req, None)
        if future is not None:
            if ok:
                future.set_result(value)
            else:
                future.set_exception(value)

    def receive(self) -> str:
        hub, service = self.hub, self.service
        assert hub is not None and service is not None
        while True:
            if os.getppid() != self.cfg.parent_pid:
                self._fail_pending()
                return "the service is gone"
            try:
                if not self.conn.poll(0.5):
                    continue
                messages = self.conn.recv()
            except (EOFError, OSError):
                self._fail_pending()
                return "the service closed the pipe"
            for msg in messages:
                kind = msg[0]
                if kind == "hub":
                    hub.mirror(*msg[1:])
                elif kind == "lease":
                    hub.lease_changed(*msg[1:])
                elif kind == "estop":  # the halt first, on this thread: the next tick stops
                    service.loop.halted = True
                    threading.Thread(target=self.answer, args=msg[1:], daemon=True).start()
                elif kind == "call":
                    _, req, name, args, kwargs = msg
                    if name in INLINE_CALLS:
                        self.answer(req, name, args, kwargs)
                    else:
                        threading.Thread(
                            target=self.answer, args=(req, name, args, kwargs), daemon=True
                        ).start()
                elif kind == "store_reply":
                    self._settle(msg)
                elif kind == "shutdown":
                    return "asked to stop"

    def run(self) -> None:
        from backend.control.loop import LoopConfig  # noqa: PLC0415
        from backend.control.service import ControlService  # noqa: PLC0415
        from backend.runtime import make_robot  # noqa: PLC0415
        from backend.view.service import ViewService  # noqa: PLC0415

        settings = self.cfg.settings
        clock = make_clock(settings, self.cfg.clock_t0)
        robot = make_robot(settings)
        config = LoopConfig(
            rate_hz=robot.control_rate_hz,
            v_max=settings.v_max,
            input_timeout_s=settings.input_timeout_s,
        )
        self.hub = MirrorHub(clock.now, self.outbox)
        store = ShippingStore(self.outbox, self.call_parent)
        service = ControlService(
            robot,
            store,
            config=config,
            clock=clock,
            settings_snapshot=settings.model_dump(mode="json"),
            rehearsal=settings.rehearsal,
            cpu_wakeup_latency_us=settings.cpu_wakeup_latency_us,
            hub=self.hub,
        )
        self.service = service
        service.add_trial_end_listener(
            lambda trial_id, status, success: self.outbox.put(
                ("trial_end", trial_id, status, success)
            )
        )
        sender = threading.Thread(target=self.sender, name="control-sender", daemon=True)
        sender.start()
        receiver_started = False
        try:
            service.start()
            self.view = ViewService.start(
                service,
                settings,
                host=settings.viser_host,
                show_alpha=lambda: service.alpha_shown,
                alpha_blind=lambda: service.blind,
            )
            self.send(
                (
                    "ready",
                    {
                        "pid": os.getpid(),
                        "robot": robot.name,
                        "rate_hz": config.rate_hz,
                        "config": config,
                        "viser_port": self.view.participant_port,
                        "viser_experimenter_port": self.view.experimenter_port,
                        "snapshot": service.snapshot(),
                    },
                )
            )
            threading.Thread(target=self.snapshots, name="control-snapshots", daemon=True).start()
            receiver_started = True
            why = self.receive()
            log.info("control process stopping: %s", why)
        finally:
            if not receiver_started:
                log.exception("the control process could not start")
            with contextlib.suppress(Exception):
                if self.view is not None:
                    self.view.stop()
            # Closing the running trial needs the parent's answers: keep receiving them.
            closer = threading.Thread(target=self._receive_replies, daemon=True)
            closer.start()
            try:
                service.shutdown()
            finally:
                deadline = time.monotonic() + 5.0
                while self.outbox._items and time.monotonic() < deadline:
                    time.sleep(0.01)
                self._stopping.set()
                sender.join(2.0)
                with contextlib.suppress(OSError, ValueError):
                    self.send(("bye",))

    def _receive_replies(self) -> None:
        while True:
            try:
                messages = self.conn.recv()
            except (EOFError, OSError):
                self._fail_pending()
                return
            for msg in messages:
                if msg[0] == "store_reply":
                    self._settle(msg)


def run_control_process(conn: Connection, cfg: ControlConfig) -> None:
    """The control process's entry point (``multiprocessing``, ``spawn``).

    Ctrl-C in a terminal goes to the whole process group: the control process ignores
    SIGINT and lets the service stop it (the running trial is closed through the service).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # Every thread of this process at SCHED_FIFO 1 (the control thread raises itself to 50),
    # whatever the service's own threads run at: when one of them holds this process's GIL,
    # no ordinary process may park it while the control thread waits (a priority inversion).
    raise_service_priority()
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s [control] %(message)s"
    )
    _Child(conn, cfg).run()
