"""Benchmark of the live view beside the real 500 Hz control loop.

:func:`bench_view` runs the real :class:`~backend.control.loop.ControlLoop` on
the twin in this process, driven by a sinusoidal joystick (so the whole arm
moves and alpha changes every frame), first alone, then with the 3D views
started as the server starts them (``mode="process"``: both viser servers in
their own process, fed through shared memory by a tick listener; or
``mode="thread"``: the previous arrangement, on threads of this process, for
comparison). With ``viewers`` one websocket viewer per display (in a third
process, as browsers would be) makes the servers serialize and send.

It reports, for the loop alone and beside the view: how late ticks started
(``loop_*_late_ms_p50/p99/max``), the period jitter (``loop_*_jitter_ms_*``:
the gap between successive tick starts minus the period, absolute), missed
ticks; the cost of the tick listener on publishing ticks (``publish_us_*``);
and the view's own frame update time (``frame_update_ms_*``; goal: p95 at most
5 ms). Nothing here asserts on time: run it on the machine that matters.
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from types import SimpleNamespace
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from backend.control.loop import ControlLoop, RealTimeClock, RunStats
from backend.control.sample import Sample
from backend.inputs.state import InputState, LatestInput
from backend.robots.twin import TwinRobot
from backend.storage.recorder import NullRecorder
from backend.view.probe import ViserProbe
from backend.view.publisher import DEFAULT_RATE_HZ
from backend.view.service import InProcessViewService, ViewService
from sim.tasks import goal_position

log = logging.getLogger(__name__)

#: The sinusoidal joystick: frequency (Hz) of the stick's circle and of alpha's swing.
_STICK_FREQ_HZ = 0.25
_ALPHA_FREQ_HZ = 0.5
_SETTLE_S = 0.5  # loop time after the view starts, not measured (its first frames)


def _p(values: npt.ArrayLike, q: float) -> float:
    arr = np.asarray(values, dtype=float)
    return float(np.percentile(arr, q)) if arr.size else math.nan


def _max(values: npt.ArrayLike) -> float:
    arr = np.asarray(values, dtype=float)
    return float(arr.max()) if arr.size else math.nan


def _loop_figures(prefix: str, stats: RunStats, period: float) -> dict[str, Any]:
    late_ms = np.asarray(stats.lateness, dtype=float) * 1e3
    starts = np.asarray(stats.tick_starts, dtype=float)
    jitter_ms = np.abs(np.diff(starts) - period) * 1e3 if starts.size > 1 else np.zeros(0)
    compute_ms = np.asarray(stats.compute_ns, dtype=float) / 1e6
    return {
        f"{prefix}_ticks": stats.ticks,
        f"{prefix}_missed_ticks": stats.missed_ticks,
        f"{prefix}_late_ms_p50": _p(late_ms, 50),
        f"{prefix}_late_ms_p99": _p(late_ms, 99),
        f"{prefix}_late_ms_max": _max(late_ms),
        f"{prefix}_jitter_ms_p50": _p(jitter_ms, 50),
        f"{prefix}_jitter_ms_p99": _p(jitter_ms, 99),
        f"{prefix}_jitter_ms_max": _max(jitter_ms),
        f"{prefix}_compute_ms_p50": _p(compute_ms, 50),
        f"{prefix}_compute_ms_p99": _p(compute_ms, 99),
    }


def _drain_viewers(host: str, conn: Connection) -> None:
    """(In a viewer process.) Read the ports it is sent like a browser until told to stop."""
    ports: list[int] = conn.recv()
    stop = threading.Event()
    received: list[int] = []
    with contextlib.ExitStack() as stack:
        threads = []
        for port in ports:
            probe = ViserProbe(host, port, with_arrays=False)
            stack.callback(probe.close)

            def drain(p: ViserProbe = probe) -> None:
                received.append(p.drain(stop))

            thread = threading.Thread(target=drain, daemon=True)
            thread.start()
            threads.append(thread)
        conn.send("connected")
        conn.poll(None)
        stop.set()
        for thread in threads:
            thread.join(2.0)
    conn.send(int(sum(received)))


class _BenchService:
    """What the view needs of ``ControlService``: robot, loop, tick listeners (timed)."""

    def __init__(self, robot: TwinRobot, loop: ControlLoop) -> None:
        self.robot = robot
        self.loop = loop
        self.listeners: list[Callable[[Sample], None]] = []
        #: Frames written so far (the view's counter), to tell publishing ticks apart.
        self.frames: Callable[[], int] = lambda: 0
        #: Time (ns) the listeners took on each tick that published a frame.
        self.publish_ns: list[int] = []

    def add_tick_listener(self, listener: Callable[[Sample], None]) -> None:
        self.listeners.append(listener)

    def on_tick(self, sample: Sample) -> None:
        if not self.listeners:
            return
        before = self.frames()
        t0 = time.perf_counter_ns()
        for listener in self.listeners:
            listener(sample)
        dt = time.perf_counter_ns() - t0
        if self.frames() != before:
            self.publish_ns.append(dt)


def bench_view(
    seconds: float = 5.0,
    *,
    baseline_s: float = 2.0,
    rate_hz: float = DEFAULT_RATE_HZ,
    viewers: bool = True,
    mode: Literal["process", "thread"] = "process",
    publish_every: int | None = None,
    nice: int = 5,
    task: str = "cylinder",
    goal: str = "far",
) -> dict[str, Any]:
    """Run the 500 Hz loop ``baseline_s`` alone, then ``seconds`` beside the view; figures.

    ``rate_hz`` is the view's update rate; ``publish_every`` the ticks between
    published frames (default as the server: about two per view update);
    ``mode`` where the view runs (see the module doc); ``nice`` the view
    process's added niceness. Times in ms unless the
    name says us.
    """
    if not seconds > 0:
        raise ValueError(f"seconds must be positive, got {seconds!r}")
    if mode not in ("process", "thread"):
        raise ValueError(f"mode must be 'process' or 'thread', got {mode!r}")
    robot = TwinRobot()
    robot.connect()
    robot.reset(task, goal)
    inputs = LatestInput()
    holder: dict[str, _BenchService] = {}

    def on_tick(s: Sample) -> None:
        phase = 2 * math.pi * _STICK_FREQ_HZ * s.t
        alpha = 0.5 + 0.4 * math.sin(2 * math.pi * _ALPHA_FREQ_HZ * s.t)
        stick = InputState(
            x=0.6 * math.sin(phase),
            y=0.6 * math.cos(phase),
            twist=0.0,
            grasp=False,
            alpha=alpha,
            t_read=s.t,
        )
        inputs.put(stick)
        holder["service"].on_tick(s)

    loop = ControlLoop(
        robot,
        inputs,
        NullRecorder(),
        goal_position(task, goal),
        clock=RealTimeClock(),
        on_tick=on_tick,
    )
    service = holder["service"] = _BenchService(robot, loop)
    inputs.put(InputState(x=0.0, y=0.6, twist=0.0, grasp=False, alpha=0.5, t_read=0.0))
    period = loop.config.period_s
    settings = SimpleNamespace(viser_port=0, viser_experimenter_port=0, view_rate_hz=rate_hz)
    figures: dict[str, Any] = {
        "mode": mode,
        "seconds": seconds,
        "rate_hz": rate_hz,
        "viewers": viewers,
        "nice": nice if mode == "process" else None,
    }
    try:
        if baseline_s > 0:
            figures.update(_loop_figures("loop_alone", loop.run(duration_s=baseline_s), period))
        with contextlib.ExitStack() as stack:
            viewer_bytes: list[int] = []
            if viewers:  # started first: its imports overlap the view's start
                ctx = multiprocessing.get_context("spawn")
                conn, child_conn = ctx.Pipe()
                drainer = ctx.Process(
                    target=_drain_viewers,
                    args=("127.0.0.1", child_conn),
                    name="bench-viewers",
                    daemon=True,
                )
                drainer.start()
                child_conn.close()

                def stop_viewers() -> None:
                    with contextlib.suppress(OSError):
                        conn.send("stop")
                        if conn.poll(10.0):
                            viewer_bytes.append(int(conn.recv()))
                    drainer.join(5.0)
                    if drainer.is_alive():
                        drainer.kill()
                        drainer.join(2.0)
                    conn.close()

                stack.callback(stop_viewers)
            view: Any
            if mode == "process":
                view = ViewService.start(service, settings, publish_every=publish_every, nice=nice)
                channel = view.channel
                service.frames = lambda: channel.frames_written
            else:
                view = InProcessViewService.start(service, settings)
            stack.callback(view.stop)
            if viewers:
                conn.send([view.participant_port, view.experimenter_port])
                if not conn.poll(30.0) or conn.recv() != "connected":
                    raise RuntimeError("the bench's viewers did not connect")
            loop.run(duration_s=_SETTLE_S)  # the views' first frames (meshes) are sent
            service.publish_ns.clear()
            figures.update(_loop_figures("loop_view", loop.run(duration_s=seconds), period))
            stats = view.stats(5.0) if mode == "process" else view.stats()
            publish_ns = list(service.publish_ns)
        frame = stats.get("frame_update_ms") or {}
        publishing = np.asarray(publish_ns, dtype=float) / 1e3
        figures.update(
            publish_every=getattr(view, "publish_every", None),
            view_responding=stats.get("responding", True),
            publish_us_p50=_p(publishing, 50),
            publish_us_p99=_p(publishing, 99),
            publish_us_max=_max(publishing),
            frames=frame.get("frames"),
            frame_update_ms_p50=frame.get("p50"),
            frame_update_ms_p95=frame.get("p95"),
            frame_update_ms_max=frame.get("max"),
            frame_cpu_ms_p50=frame.get("cpu_p50"),
            frame_cpu_ms_p95=frame.get("cpu_p95"),
            frame_errors=frame.get("errors"),
            frames_skipped=frame.get("skipped"),
            viewer_bytes=sum(viewer_bytes),
        )
    finally:
        robot.disconnect()
    log.info("bench view: %s", figures)
    return figures


if __name__ == "__main__":  # python -m backend.view.bench [seconds] [thread] [noviewers] [nice=N]
    import json
    import sys

    logging.basicConfig(level=logging.WARNING)
    args = sys.argv[1:]
    result = bench_view(
        float(args[0]) if args and args[0][0].isdigit() else 5.0,
        mode="thread" if "thread" in args else "process",
        viewers="noviewers" not in args,
        nice=next((int(a[5:]) for a in args if a.startswith("nice=")), 5),
    )
    print(json.dumps(result, indent=2))
