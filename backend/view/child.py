"""The view process: both viser servers and the publisher, fed from the frame channel.

:func:`run_view_process` is the entry point :class:`backend.view.process.ViewProcess`
starts (``spawn``). It attaches to the shared-memory channel, builds the
participant display and the experimenter view (the task's model from
``sim.scene.build_model``, compiled here: the model never crosses the process
boundary, only the task's index), starts the publisher at the configured rate,
and reports the ports actually taken over its pipe: ``("ready", {...})``, or
``("error", summary, traceback)`` if anything failed. Then it answers
``("stats", request_id)`` and ends on ``("stop",)``, when the pipe closes, or
when its parent is gone (checked every ``poll_s``). Ctrl-C in a terminal goes
to the whole process group: the view ignores SIGINT and lets the server stop it.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import os
import signal
import sys
import traceback
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

from backend.view.channel import ChannelFrame, FrameChannel
from backend.view.displays import ExperimenterDisplay, ParticipantDisplay
from backend.view.frame import ViewFrame
from backend.view.publisher import ViewPublisher
from sim import scene as sim_scene
from sim.tasks import TASK_NAMES

log = logging.getLogger(__name__)

_LOG_FORMAT = "%(asctime)s %(levelname)s [view %(process)d] %(name)s: %(message)s"


@dataclass(frozen=True)
class ViewConfig:
    """What the view process is started with (pickled to it once)."""

    channel: str  # the shared-memory segment's name
    host: str
    participant_port: int
    experimenter_port: int
    rate_hz: float
    task: str  # drawn until the first frame says otherwise
    timestep: float  # the twin's (the models are compiled with it, as the twin's are)
    parent_pid: int
    log_level: int = logging.INFO
    fast_poses: bool = True
    poll_s: float = 0.2
    #: Added to the process's niceness: on a machine short of cores, the scheduler then
    #: favours the control loop's process over the view's (0: leave it). It applies only
    #: under the normal scheduler; a view started by a real-time service inherits the
    #: service's SCHED_FIFO 1, below the control thread (backend/control/realtime.py).
    nice: int = 5


class ChannelFrameSource:
    """``get_frame`` for the publisher: the channel's newest frame as a :class:`ViewFrame`.

    Returns the same object while nothing new was written (the publisher then
    skips). The model is the frame's task's (compiled on first use, then cached);
    a frame whose body count does not fit that model is skipped and counted.
    """

    def __init__(self, channel: FrameChannel, *, task: str, timestep: float) -> None:
        self.channel = channel
        self.timestep = timestep
        self.task = task
        self.model: Any = self._model(task)
        #: Frames skipped: unknown task index, or bodies not matching the model.
        self.mismatched = 0
        self._read: ChannelFrame | None = None
        self._frame: ViewFrame | None = None
        # The last few frames made, with their channel frame numbers (for number_of).
        self._made: collections.deque[tuple[ViewFrame, int]] = collections.deque(maxlen=4)

    def _model(self, task: str) -> Any:
        return sim_scene.build_model(task, timestep=self.timestep)

    def __call__(self) -> ViewFrame | None:
        read = self.channel.read()
        if read is None or read is self._read:
            return self._frame
        self._read = read
        index = read.task_index
        if not 0 <= index < len(TASK_NAMES):
            return self._mismatch(f"unknown task index {index}")
        task = TASK_NAMES[index]
        if task != self.task:
            self.model = self._model(task)  # (the displays rebuild on the new model object)
            self.task = task
            log.info("task is now %s", task)
        if read.xpos.shape[0] != self.model.nbody:
            return self._mismatch(
                f"{read.xpos.shape[0]} bodies for task {task} of {self.model.nbody}"
            )
        self._frame = ViewFrame(
            model=self.model,
            xpos=read.xpos,
            xquat=read.xquat,
            alpha=read.alpha,
            show_alpha=read.show_alpha,
            p_tcp=read.p_tcp,
            p_goal=read.p_goal,
            a_user=read.a_user,
            a_robot=read.a_robot,
            a_out=read.a_out,
            goal_posterior=read.goal_posterior,
            goal_candidates=read.goal_candidates,
        )
        self._made.append((self._frame, read.frame))
        return self._frame

    def number_of(self, frame: ViewFrame | None) -> int | None:
        """The channel's frame number of ``frame``, one of the last few returned (else None)."""
        for made, number in reversed(self._made):
            if made is frame:
                return number
        return None

    def _mismatch(self, why: str) -> ViewFrame | None:
        self.mismatched += 1
        if self.mismatched <= 5:
            log.error("frame %d skipped: %s", self._read.frame if self._read else -1, why)
        return self._frame


def _jsonable(figures: dict[str, Any]) -> dict[str, Any]:
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in figures.items()}


class _View:
    """The running displays and publisher in the view process."""

    def __init__(self, cfg: ViewConfig, stack: contextlib.ExitStack) -> None:
        self.cfg = cfg
        self.channel = FrameChannel.attach(cfg.channel)
        stack.callback(self.channel.close)
        self.source = ChannelFrameSource(self.channel, task=cfg.task, timestep=cfg.timestep)
        model = self.source.model
        self.participant = ParticipantDisplay(
            model, host=cfg.host, port=cfg.participant_port, fast_poses=cfg.fast_poses
        )
        stack.callback(self.participant.stop)
        self.experimenter = ExperimenterDisplay(
            model, host=cfg.host, port=cfg.experimenter_port, fast_poses=cfg.fast_poses
        )
        stack.callback(self.experimenter.stop)
        self.publisher = ViewPublisher(
            self.source, (self.participant, self.experimenter), rate_hz=cfg.rate_hz
        )
        self.publisher.start()
        stack.callback(self.publisher.stop)

    def ports(self) -> dict[str, Any]:
        return {
            "participant_port": self.participant.port,
            "experimenter_port": self.experimenter.port,
            "pid": os.getpid(),
        }

    def stats(self) -> dict[str, Any]:
        alpha = self.participant.alpha
        return {
            "rate_hz": self.publisher.rate_hz,
            "publishing": self.publisher.running,
            "frame_update_ms": _jsonable(dict(self.publisher.frame_update_ms())),
            "task": self.source.task,
            "last_frame": self.channel.frames_written,
            "last_frame_shown": self.source.number_of(self.publisher.last_frame),
            "frames_mismatched": self.source.mismatched,
            "read_retries": self.channel.read_retries,
            "read_misses": self.channel.read_misses,
            "rebuilds": self.participant.scene.rebuilds,
            "alpha_shown": None if math.isnan(alpha) else alpha,
            "show_alpha": self.participant.show_alpha,
            "participant_clients": len(self.participant.server.get_clients()),
            "experimenter_clients": len(self.experimenter.server.get_clients()),
        }


def _send(conn: Connection, message: tuple[Any, ...]) -> bool:
    try:
        conn.send(message)
    except (OSError, ValueError):  # the parent is gone (or closed its end)
        return False
    return True


def _serve(conn: Connection, view: _View, cfg: ViewConfig) -> str:
    """Answer the parent until told to stop or it is gone; returns why it ended."""
    while True:
        if os.getppid() != cfg.parent_pid:
            return "the server process is gone"
        try:
            if not conn.poll(cfg.poll_s):
                continue
            message = conn.recv()
        except (EOFError, OSError):
            return "the server closed the pipe"
        kind = message[0] if isinstance(message, tuple) and message else None
        if kind == "stop":
            return "asked to stop"
        if kind == "stats":
            if not _send(conn, ("stats", message[1], view.stats())):
                return "the server closed the pipe"
        else:
            log.warning("unknown request %r ignored", message)


def run_view_process(conn: Connection, cfg: ViewConfig) -> None:
    """The view process's main: serve both displays from the channel (see the module doc)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=cfg.log_level, format=_LOG_FORMAT, stream=sys.stderr, force=True)
    if cfg.nice:
        try:
            os.nice(cfg.nice)
        except OSError as exc:
            log.warning("could not lower the view's priority: %s", exc)
    try:
        with contextlib.ExitStack() as stack:
            try:
                view = _View(cfg, stack)
            except BaseException as exc:
                log.exception("the view could not start")
                _send(conn, ("error", f"{type(exc).__name__}: {exc}", traceback.format_exc()))
                raise SystemExit(1) from None
            _send(conn, ("ready", view.ports()))
            log.info(
                "3D views up: participant on port %d, experimenter on port %d, %g Hz",
                view.participant.port,
                view.experimenter.port,
                cfg.rate_hz,
            )
            reason = _serve(conn, view, cfg)
            log.info("view process stopping: %s", reason)
    finally:
        conn.close()
