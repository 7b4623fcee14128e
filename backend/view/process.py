"""The 3D views in a process of their own, fed through shared memory from the control loop.

A viser frame costs a couple of milliseconds of Python; on the server's GIL that
made the 500 Hz control loop late. So both viser servers and their publisher run
in a separate process (:mod:`backend.view.child`, started with ``spawn``: the
server has threads, which ``fork`` would copy half-alive), and the control
thread hands them each frame through a :class:`~backend.view.channel.FrameChannel`:
a few microseconds of memory writes every ``publish_every``-th tick, never a
wait, never a raise.

:meth:`ViewProcess.start` is what ``backend.runtime`` calls (as ``ViewService``)
once the control service runs. It starts the process, waits for it to report the
ports it took (viser takes the next free one when a port is busy), and adds a
tick listener to the control service. :meth:`ViewProcess.stats` asks the process
for its frame figures over a pipe (from the API thread, never the control
thread); :meth:`ViewProcess.stop` stops it and removes the shared memory, also
when the process died.
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing
import os
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from backend.control.sample import Sample
from backend.view.channel import FrameChannel
from backend.view.child import ViewConfig, run_view_process
from backend.view.displays import DEFAULT_HOST, EXPERIMENTER_PORT, PARTICIPANT_PORT
from backend.view.frame import padded_belief
from backend.view.publisher import DEFAULT_RATE_HZ, MAX_RATE_HZ, MIN_RATE_HZ
from sim import scene as sim_scene
from sim.scene_poses import ScenePoses
from sim.tasks import TASK_NAMES

log = logging.getLogger(__name__)

#: How long to wait for the view process to report its ports (imports and the first
#: model compile take a few seconds on a loaded machine).
START_TIMEOUT_S = 60.0
#: How long :meth:`ViewProcess.stats` waits for the process's answer.
STATS_TIMEOUT_S = 0.25
#: Requests left unanswered after which :meth:`ViewProcess.stats` stops sending more
#: (a hung process must not fill the pipe and block the caller); answers reset it.
_MAX_UNANSWERED = 20
_LOG_FIRST = 5
_NAN3 = np.full(3, math.nan)
_NAN3.flags.writeable = False
_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False


class ViewStartError(RuntimeError):
    """The view process did not come up; the message says why and what to check."""


class _Loop(Protocol):
    """What the view reads of ``backend.control.loop.ControlLoop``."""

    @property
    def latest(self) -> Sample | None: ...

    @property
    def p_goal(self) -> Any: ...

    @property
    def config(self) -> Any: ...  # a LoopConfig: its rate_hz


class SceneSource(Protocol):
    """What the view draws from: a ``backend.robots.base.Robot`` (or a ``sim.twin.Twin``)."""

    def read_scene(self) -> ScenePoses: ...


class _Service(Protocol):
    """What the view needs of ``backend.control.service.ControlService``."""

    @property
    def robot(self) -> SceneSource: ...  # its ``read_scene`` is what the view draws

    @property
    def loop(self) -> _Loop: ...

    def add_tick_listener(self, listener: Callable[[Sample], None]) -> None: ...


class _ViewSettings(Protocol):
    """What the view needs of ``backend.config.Settings``."""

    @property
    def viser_port(self) -> int: ...

    @property
    def viser_experimenter_port(self) -> int: ...

    @property
    def view_rate_hz(self) -> float: ...


def max_bodies(timestep: float = 0.002) -> int:
    """The largest body count over every task's model (what the channel must hold)."""
    return max(int(sim_scene.build_model(t, timestep=timestep).nbody) for t in TASK_NAMES)


def publish_every_for(loop_rate_hz: float, view_rate_hz: float) -> int:
    """Ticks between published frames: about two frames per view update (4 at 500/60 Hz)."""
    return max(1, int(loop_rate_hz // (2.0 * view_rate_hz)))


class ViewProcess:
    """The view process, its frame channel and pipe, seen from the server process.

    Make one with :meth:`start` (for a control service) or :meth:`open` (just the
    process; feed it with :meth:`publish`). ``show_alpha`` (a bool, or a callable
    read at each published frame, on the control thread: keep it trivial) says
    whether the participant sees alpha; ``alpha_blind`` (likewise) withholds alpha
    from both views (the perception test, for a blind experimenter): the frame
    then carries no alpha, and no command arrows (their blend shows alpha).
    """

    def __init__(
        self,
        process: multiprocessing.process.BaseProcess,
        conn: Connection,
        channel: FrameChannel,
        *,
        host: str,
        participant_port: int,
        experimenter_port: int,
        rate_hz: float,
        publish_every: int,
    ) -> None:
        self.process = process
        self.channel = channel
        self.host = host
        self.participant_port = participant_port
        self.experimenter_port = experimenter_port
        self.rate_hz = rate_hz
        self.publish_every = publish_every
        self.show_alpha: bool | Callable[[], bool] = True
        self.alpha_blind: bool | Callable[[], bool] = False
        #: Published frames that raised (logged, first few; the control thread carries on).
        self.publish_errors = 0
        self._conn = conn
        self._conn_lock = threading.Lock()
        self._request = 0
        self._unanswered = 0
        self._stopped = False
        self._death_logged = False
        self._ticks = 0
        self._source: SceneSource | None = None
        self._loop: _Loop | None = None
        self._task_index = {name: i for i, name in enumerate(TASK_NAMES)}

    # -- starting ------------------------------------------------------------------------

    @classmethod
    def open(
        cls,
        *,
        host: str = DEFAULT_HOST,
        participant_port: int = PARTICIPANT_PORT,
        experimenter_port: int = EXPERIMENTER_PORT,
        rate_hz: float = DEFAULT_RATE_HZ,
        task: str = TASK_NAMES[0],
        timestep: float = 0.002,
        publish_every: int = 8,
        bodies: int | None = None,
        fast_poses: bool = True,
        nice: int = 5,
        start_timeout_s: float = START_TIMEOUT_S,
    ) -> ViewProcess:
        """Start the view process and wait until it reports its ports.

        ``rate_hz`` is the displays' update rate; ``task`` the scene drawn until
        the first frame; ``timestep`` the twin's; ``bodies`` the channel's capacity
        (default: :func:`max_bodies`); ``nice`` is added to the view process's
        niceness (the control loop's process keeps the CPU when cores are short).
        Raises :class:`ViewStartError` (with the process's own error when it
        reported one) if it is not up within ``start_timeout_s``; nothing is left
        running then.
        """
        if not MIN_RATE_HZ <= rate_hz <= MAX_RATE_HZ:
            raise ValueError(
                f"rate_hz must be in [{MIN_RATE_HZ:g}, {MAX_RATE_HZ:g}] Hz, got {rate_hz!r}"
            )
        if publish_every < 1:
            raise ValueError(f"publish_every must be at least 1 tick, got {publish_every!r}")
        if task not in TASK_NAMES:
            raise ValueError(f"unknown task {task!r}; known: {', '.join(TASK_NAMES)}")
        channel = FrameChannel.create(bodies if bodies is not None else max_bodies(timestep))
        ctx = multiprocessing.get_context("spawn")
        conn, child_conn = ctx.Pipe(duplex=True)
        config = ViewConfig(
            channel=channel.name,
            host=host,
            participant_port=participant_port,
            experimenter_port=experimenter_port,
            rate_hz=float(rate_hz),
            task=task,
            timestep=float(timestep),
            parent_pid=os.getpid(),
            log_level=logging.getLogger("backend").getEffectiveLevel(),
            fast_poses=fast_poses,
            nice=nice,
        )
        # daemon: should the server exit without stop(), multiprocessing ends it too.
        process = ctx.Process(
            target=run_view_process, args=(child_conn, config), name="soalab-view", daemon=True
        )
        try:
            process.start()
            child_conn.close()
            ports = _await_ready(process, conn, start_timeout_s, host)
        except BaseException:
            _end(process, 0.0)
            conn.close()
            channel.destroy()
            raise
        view = cls(
            process,
            conn,
            channel,
            host=host,
            participant_port=int(ports["participant_port"]),
            experimenter_port=int(ports["experimenter_port"]),
            rate_hz=float(rate_hz),
            publish_every=publish_every,
        )
        log.info(
            "3D views in process %d: participant on port %d, experimenter on port %d "
            "(a frame every %d ticks, shown at %g Hz; channel %s)",
            process.pid,
            view.participant_port,
            view.experimenter_port,
            publish_every,
            rate_hz,
            channel.name,
        )
        return view

    @classmethod
    def start(
        cls,
        service: _Service,
        settings: _ViewSettings,
        *,
        host: str = DEFAULT_HOST,
        show_alpha: bool | Callable[[], bool] = True,
        alpha_blind: bool | Callable[[], bool] = False,
        publish_every: int | None = None,
        nice: int = 5,
        start_timeout_s: float = START_TIMEOUT_S,
    ) -> ViewProcess:
        """Start the views for ``service``'s robot and publish from its control loop.

        Writes a first frame, then adds :meth:`on_tick` as the service's tick
        listener: a frame every ``publish_every`` ticks (default
        :func:`publish_every_for` the loop's rate and ``settings.view_rate_hz``).
        """
        robot = service.robot
        task = robot.read_scene().task
        loop = service.loop
        rate = float(settings.view_rate_hz)
        every = publish_every or publish_every_for(float(loop.config.rate_hz), rate)
        view = cls.open(
            host=host,
            participant_port=settings.viser_port,
            experimenter_port=settings.viser_experimenter_port,
            rate_hz=rate,
            task=task if task in TASK_NAMES else TASK_NAMES[0],
            publish_every=every,
            nice=nice,
            start_timeout_s=start_timeout_s,
        )
        view.show_alpha = show_alpha
        view.alpha_blind = alpha_blind
        view.follow(robot, loop)
        service.add_tick_listener(view.on_tick)
        return view

    def follow(self, source: SceneSource, loop: _Loop) -> None:
        """Draw ``source`` with ``loop``'s goal from now on (:meth:`on_tick`); writes a frame now.

        Call it before the tick listener is added (one writer at a time).
        """
        self._source, self._loop = source, loop
        self.publish(source, getattr(loop, "latest", None), loop.p_goal)

    # -- on the control thread ----------------------------------------------------------------

    def on_tick(self, sample: Sample) -> None:
        """The tick listener: every ``publish_every``-th tick, :meth:`publish` the scene now.

        Runs on the control thread; costs a counter on most ticks and a few
        microseconds on the others; never raises, never waits.
        """
        if self._stopped:
            return
        self._ticks += 1
        if self._ticks % self.publish_every:
            return
        loop, source = self._loop, self._source
        if loop is not None and source is not None:
            self.publish(source, sample, loop.p_goal)

    def publish(
        self, source: SceneSource, sample: Sample | None, p_goal: npt.ArrayLike | None
    ) -> bool:
        """Write a frame of ``source``'s scene now with tick ``sample`` (None: no tick yet).

        ``source`` is the robot (its ``read_scene``); ``p_goal`` None hides the goal
        marker. Memory writes only (and the robot's scene read): call it from one
        thread at a time (the control thread). Returns whether a frame was
        written; never raises.
        """
        if self._stopped:
            return False
        try:
            show = self.show_alpha
            if callable(show):
                show = show()
            blind = self.alpha_blind
            if callable(blind):
                blind = blind()
            scene = source.read_scene()
            goal = _NAN3 if p_goal is None else p_goal
            if sample is None:
                alpha, p_tcp = math.nan, scene.p_tcp_base_m
                a_user = a_robot = a_out = _ZERO3
            else:
                alpha, p_tcp = sample.alpha, sample.p_tcp
                a_user, a_robot, a_out = sample.a_user, sample.a_robot, sample.a_out
            if blind:  # alpha, and the arrows it could be read from
                alpha = math.nan
                a_user = a_robot = a_out = _ZERO3
            posterior, candidates = padded_belief(
                () if sample is None else sample.goal_posterior,
                getattr(self._loop, "goal_candidates", None),
            )
            return self.channel.write(
                task_index=self._task_index.get(scene.task, -1),
                xpos=scene.xpos_base_m,
                xquat=scene.xquat_base,
                alpha=alpha,
                show_alpha=bool(show),
                p_tcp=p_tcp,
                p_goal=goal,
                a_user=a_user,
                a_robot=a_robot,
                a_out=a_out,
                goal_posterior=posterior,
                goal_candidates=candidates.reshape(-1),
            )
        except Exception:
            self.publish_errors += 1
            if self.publish_errors <= _LOG_FIRST:
                log.exception(
                    "a view frame could not be published (%d so far)", self.publish_errors
                )
            return False

    # -- any other thread ------------------------------------------------------------------

    @property
    def alive(self) -> bool:
        """Whether the view process runs."""
        return self.process.is_alive()

    @property
    def pid(self) -> int | None:
        """The view process's id."""
        return self.process.pid

    def stats(self, timeout_s: float = STATS_TIMEOUT_S) -> dict[str, Any]:
        """Ports, liveness and the view process's frame figures (JSON-ready).

        ``alive`` False (with ``exitcode``) when the process died or was stopped;
        ``responding`` False when it did not answer within ``timeout_s``. Then
        ``frame_update_ms`` is None; otherwise the process's publisher figures
        (ms: p50, p95, max, count, frames, skipped, errors, overruns; None for NaN).
        Call from the API side (it waits up to ``timeout_s``), not the control thread.
        """
        alive = self.alive
        out: dict[str, Any] = {
            "alive": alive,
            "pid": self.pid,
            "exitcode": self.process.exitcode,
            "participant_port": self.participant_port,
            "experimenter_port": self.experimenter_port,
            "rate_hz": self.rate_hz,
            "publish_every": self.publish_every,
            "frames_written": self.channel.frames_written,
            "frames_dropped": self.channel.dropped,
            "publish_errors": self.publish_errors,
            "publishing": False,
            "responding": False,
            "frame_update_ms": None,
        }
        if not alive:
            if not self._stopped and not self._death_logged:
                self._death_logged = True
                log.error(
                    "the 3D view process %s died (exit code %s); the control loop runs on, "
                    "the participant's display is frozen",
                    self.pid,
                    self.process.exitcode,
                )
            return out
        child = self._ask_stats(timeout_s)
        if child is not None:
            out.update(child)
            out["responding"] = True
        return out

    def _ask_stats(self, timeout_s: float) -> dict[str, Any] | None:
        if not self._conn_lock.acquire(timeout=timeout_s):
            return None
        try:
            if self._stopped:
                return None
            if self._unanswered < _MAX_UNANSWERED:
                self._request += 1
                self._conn.send(("stats", self._request))
                self._unanswered += 1
            deadline = time.monotonic() + timeout_s
            while (left := deadline - time.monotonic()) > 0 and self._conn.poll(left):
                message = self._conn.recv()
                if message[0] != "stats":
                    continue
                self._unanswered = max(0, self._unanswered - 1)
                if message[1] == self._request:
                    return dict(message[2])
            return None
        except (OSError, EOFError, ValueError):  # the process is gone
            return None
        finally:
            self._conn_lock.release()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the process (asked, then terminated, then killed) and remove the shared memory.

        Idempotent; safe after the process died. Later ticks publish nothing.
        """
        if self._stopped:
            return
        self._stopped = True
        try:
            if self.process.is_alive():
                with self._conn_lock, contextlib.suppress(OSError, ValueError):
                    self._conn.send(("stop",))
            _end(self.process, timeout_s)
        finally:
            with self._conn_lock:  # (a stats() call in flight finishes first)
                self._conn.close()
            self.channel.destroy()
        log.info("3D view process stopped (exit code %s)", self.process.exitcode)

    def __enter__(self) -> ViewProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _await_ready(
    process: multiprocessing.process.BaseProcess, conn: Connection, timeout_s: float, host: str
) -> dict[str, Any]:
    """The ports the view process reports, or :class:`ViewStartError`."""
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        try:
            ready = conn.poll(min(left, 0.1))
            message = conn.recv() if ready else None
        except (EOFError, OSError):
            process.join(1.0)
            raise ViewStartError(
                f"the 3D view process exited (code {process.exitcode}) before it reported "
                "its ports; its log (stderr) says why"
            ) from None
        if message is not None:
            if message[0] == "ready":
                return dict(message[1])
            if message[0] == "error":
                raise ViewStartError(
                    f"the 3D view process could not start: {message[1]}\n"
                    f"(in the view process)\n{message[2]}"
                )
        elif not process.is_alive():
            raise ViewStartError(
                f"the 3D view process exited (code {process.exitcode}) before it reported "
                "its ports; its log (stderr) says why"
            )
    raise ViewStartError(
        f"the 3D view process did not report its ports within {timeout_s:g} s; is "
        f"{host!r} an address of this machine, and is the machine very busy?"
    )


def _end(process: multiprocessing.process.BaseProcess, timeout_s: float) -> None:
    """Join ``process`` for ``timeout_s``; then terminate it, then kill it."""
    if process.pid is None:  # never started
        return
    process.join(timeout_s)
    if process.is_alive():
        if timeout_s > 0:
            log.warning("the 3D view process did not stop within %.1f s: terminating", timeout_s)
        process.terminate()
        process.join(2.0)
    if process.is_alive():
        process.kill()
        process.join(2.0)
