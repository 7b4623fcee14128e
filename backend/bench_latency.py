"""The end-to-end latency test: ``soalab bench latency``.

Runs the whole service (the app on uvicorn, the control loop, the view
process) with the participant display open in headless Chromium, and moves
the stick in steps from rest. Each step is time-stamped at every stage on the
loop's clock:

``input read``       the page's gamepad read (``--input page``: a faked Gamepad API in the
                     experimenter panel; its first ``getGamepads()`` after the step), or the
                     stick's kernel event time (``--input server``: synthetic
                     ``evdev.InputEvent`` reports through the real decoding, as the server
                     devices' tests feed them; there is no ``/dev/uinput`` here)
``received``         the service read the message off the WebSocket (page), or the hub took
                     it (server devices)
``used``             the first control tick using it
``sent``             that tick's command had gone to the robot
``robot responds``   the first tick whose measured TCP velocity along the command reached
                     ``RESPONSE_FRACTION`` of its speed (the twin's physics, the emulator's
                     feedback, or the arm's)
``display holds``    the participant display's page holds the moved pose: the first batch
                     of pose messages differing from the pose at rest, time-stamped in the
                     page as viser's worker hands it to the page
``drawn``            the first animation frame after it

The page's clock is mapped onto the loop's by a round trip (the reading with the
shortest round trip of several). ``stall_ms`` blocks the event loop for that
long in every state push (as a pipe round trip to the view process once did),
to show that the test sees such a stall in the ``input read -> received`` stage.
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import httpx
import numpy as np

from backend.bench_server import CHROMIUM_ARGS, chromium_path, free_ports
from backend.control.latency import StepProbe, StepStamps, latency_figures

if TYPE_CHECKING:
    from playwright.sync_api import Browser, ViewportSize

log = logging.getLogger(__name__)


class LatencyBenchError(RuntimeError):
    """The bench could not run (the service, a page or Chromium did not come up)."""


RobotChoice = Literal["twin", "gen3-emulator"]
InputChoice = Literal["page", "server"]

#: The stick's deflection for a step (alternating forward and back, so the arm stays put).
STEP_DEFLECTION = 0.8
#: The arm counts as at rest below this TCP speed (m/s), held for ``_REST_HOLD_S``.
REST_SPEED_M_S = 0.002
_REST_HOLD_S = 0.3
_REST_MIN_S = 0.6  # after a release, before the next step (the display settles too)
#: The participant display's window here: software rendering (swiftshader) of a full-size
#: window takes the page's main thread for most of a second per frame, and the page then
#: takes in its messages late; a small window keeps the drawing from hiding the rest.
DISPLAY_VIEWPORT: ViewportSize = {"width": 480, "height": 320}
#: Loading a page (viser's is one large document) on a busy 2-core machine.
_PAGE_LOAD_TIMEOUT_MS = 120_000
#: How long a page waits for the moved pose and its frame (software rendering: ~1 fps).
_DISPLAY_TIMEOUT_S = 8.0

#: Evaluated in the participant display's websocket worker (viser decodes its messages
#: there): stamps the first batch after ``__lat.arm()`` with a pose that differs from the
#: pose then held (or any pose, when none was sent since: the publisher skips still
#: frames), as the worker hands it to the page (after viser's own pacing), and flags that
#: batch for the page (ms on the worker's clock).
WORKER_PROBE = """
(() => {
  if (self.__lat) return true;
  const lat = { last: {}, ref: null, armed: false, moved: null, batches: 0, poses: 0,
                tolPos: 1e-4, tolQuat: 2e-4 };
  self.__lat = lat;
  const now = () => performance.timeOrigin + performance.now();
  lat.arm = () => { lat.ref = Object.assign({}, lat.last); lat.moved = null; lat.armed = true; };
  const differs = (a, b, tol) => a.some((v, i) => Math.abs(v - b[i]) > tol);
  const post = self.postMessage.bind(self);
  self.postMessage = (data, transfer) => {
    if (data && data.type === "message_batch") {
      const t = now();
      lat.batches += 1;
      let moved = false;
      for (const m of data.messages) {
        let key, val, tol;
        if (m.type === "SetPositionMessage") {
          key = m.name + "@p"; val = Array.from(m.position); tol = lat.tolPos;
        } else if (m.type === "SetOrientationMessage") {
          key = m.name + "@q"; val = Array.from(m.wxyz); tol = lat.tolQuat;
        } else continue;
        lat.poses += 1;
        // At rest the publisher sends no poses: after the arm, a pose never sent differs.
        if (lat.armed && (!lat.ref[key] || differs(val, lat.ref[key], tol))) moved = true;
        lat.last[key] = val;
      }
      if (moved) { lat.armed = false; lat.moved = t; data.latMoved = true; }
    }
    return post(data, transfer);
  };
  return true;
})()
"""

#: The participant display's page: the batch the worker flagged is stamped as the page's
#: main thread takes it in, and the first animation frame after it (ms, the page's clock).
DISPLAY_PROBE = """
(() => {
  const lat = { taken: null, drawn: null };
  window.__lat = lat;
  const now = () => performance.timeOrigin + performance.now();
  lat.arm = () => { lat.taken = null; lat.drawn = null; };
  const Native = window.Worker;
  window.Worker = class extends Native {
    constructor(...args) {
      super(...args);
      this.addEventListener("message", (ev) => {  // before viser's own handler
        if (!ev.data || !ev.data.latMoved) return;
        lat.taken = now();
        requestAnimationFrame(() => { lat.drawn = now(); });
      });
    }
  };
})();
"""

#: The panel's joystick, faked: ``__setStick(y)`` moves the stick; the page's first
#: ``getGamepads()`` after it is the step's read (ms on the page's clock).
STEP_PAD = """
window.__pad = {
  id: "Logitech Extreme 3D (Vendor: 046d Product: c215)", index: 0, connected: true,
  mapping: "", timestamp: 0, axes: [0, 0, 0, 0],
  buttons: Array.from({length: 12}, () => ({pressed: false, touched: false, value: 0})),
};
window.__step = { pending: false, read: null };
Navigator.prototype.getGamepads = function () {
  if (window.__step.pending) {
    window.__step.pending = false;
    window.__step.read = performance.timeOrigin + performance.now();
  }
  return [window.__pad, null, null, null];
};
window.__setStick = (y) => {
  window.__pad.axes = [0, y, 0, 0];
  window.__pad.timestamp += 1;
  window.__step.read = null;
  window.__step.pending = true;
};
"""


def _poll(read: Callable[[], Any], timeout_s: float, every_s: float = 0.005) -> Any:
    """``read()`` until it is not None, or None after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = read()
        if value is not None or time.monotonic() >= deadline:
            return value
        time.sleep(every_s)


def _display_worker(display: Any, timeout_s: float = 120.0) -> Any:
    """The display page's websocket worker, probed (``WORKER_PROBE``)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for worker in display.workers:
            with contextlib.suppress(Exception):
                if worker.evaluate("typeof WebSocket") == "function" and worker.evaluate(
                    WORKER_PROBE
                ):
                    return worker
        display.wait_for_timeout(100)  # not time.sleep: Playwright takes in its events here
    raise LatencyBenchError(
        f"the participant display's page started no worker within {timeout_s} s"
    )


def _page_offset_s(page: Any, now: Callable[[], float], tries: int = 12) -> tuple[float, float]:
    """Page time minus loop time (s) and its uncertainty (s, half the best round trip).

    Page time is ``performance.timeOrigin + performance.now()`` (ms since the epoch,
    steady within a page); the reading with the shortest round trip of ``tries`` is
    taken, at the midpoint of its round trip.
    """
    best_rtt, best = math.inf, 0.0
    for _ in range(tries):
        t0 = now()
        page_ms = float(page.evaluate("performance.timeOrigin + performance.now()"))
        t1 = now()
        if t1 - t0 < best_rtt:
            best_rtt, best = t1 - t0, page_ms / 1e3 - (t0 + t1) / 2
    return best, best_rtt / 2


class _Service:
    """The app on uvicorn in a thread of this process, on free ports, at the priority
    ``soalab serve`` runs it at (its thread and every thread and process it starts: the
    control loop, the writer, the 3D view; this process's other threads, the browser's
    driver among them, keep the normal scheduler)."""

    def __init__(self, settings: Any) -> None:
        import uvicorn  # noqa: PLC0415

        from backend.main import create_app, socket_options  # noqa: PLC0415

        self.app = create_app(settings)
        self.base_url = f"http://127.0.0.1:{settings.port}"
        config = uvicorn.Config(
            self.app,
            host="127.0.0.1",
            port=settings.port,
            **socket_options(settings),
            log_level="warning",
            timeout_graceful_shutdown=5,
        )
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self._run, name="bench-uvicorn", daemon=True)

    def _run(self) -> None:
        from backend.control.realtime import raise_service_priority  # noqa: PLC0415

        raise_service_priority()
        self.server.run()

    def start(self, timeout_s: float = 120.0) -> Any:
        """Start; the running ``Runtime`` once the health check answers."""
        self.thread.start()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not self.thread.is_alive():
                raise LatencyBenchError("the service did not start (see the log above)")
            with contextlib.suppress(httpx.HTTPError):
                health = httpx.get(self.base_url + "/api/health", timeout=1.0)
                if health.status_code == 200 and health.json()["loop_hz"]:
                    return self.app.state.runtime
            time.sleep(0.2)
        self.stop()
        raise LatencyBenchError(f"the service did not answer within {timeout_s} s")

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(30.0)


class _ServerStick:
    """The server devices' stick, synthetic: ``evdev.InputEvent`` reports through the real
    decoder and ``ServerParticipant`` on one reader thread, refreshed as the real reader does."""

    def __init__(self, runtime: Any) -> None:
        from evdev import ecodes  # noqa: PLC0415

        from backend.inputs.axes import AxisRange  # noqa: PLC0415
        from backend.inputs.server_devices import (  # noqa: PLC0415
            DEFAULT_STICK_MAPPING,
            REFRESH_S,
            AttachedDevice,
            DeviceDecoder,
            ServerParticipant,
            device_key,
        )

        self._ecodes = ecodes
        self._refresh_s = REFRESH_S
        hub = runtime.service.hub
        hub.reset_dial(0.0)  # no dial: alpha stays where the reset put it (the user alone)
        self.participant = ServerParticipant(hub, runtime.service.clock.now, time.monotonic)
        ranges = {
            ecodes.ABS_X: AxisRange(0, 1023, 63),
            ecodes.ABS_Y: AxisRange(0, 1023, 63),
            ecodes.ABS_RZ: AxisRange(0, 255, 15),
        }
        values = {ecodes.ABS_X: 512, ecodes.ABS_Y: 512, ecodes.ABS_RZ: 128}
        decoder = DeviceDecoder(ranges, values, [ecodes.BTN_TRIGGER])
        key = device_key("Logitech Extreme 3D", 0x046D, 0xC215)
        self.participant.attach(AttachedDevice(key, "stick", decoder, DEFAULT_STICK_MAPPING))
        hub.claim("server devices", force=True)
        self._commands: queue.Queue[float | None] = queue.Queue()
        self._thread = threading.Thread(target=self._run, name="bench-server-stick", daemon=True)
        self._thread.start()

    def set_stick(self, y: float) -> None:
        """Move the stick's y axis to ``y`` in [-1, 1] (a report stamped now)."""
        self._commands.put(y)

    def _run(self) -> None:
        from evdev import InputEvent  # noqa: PLC0415

        ec = self._ecodes
        while True:
            try:
                y = self._commands.get(timeout=self._refresh_s)
            except queue.Empty:
                self.participant.refresh_if_idle(self._refresh_s)
                continue
            if y is None:
                return
            t = time.monotonic()  # the kernel's stamp: CLOCK_MONOTONIC
            sec, usec = int(t), round((t % 1) * 1e6)
            raw = round(511.5 + y * 511.5)
            events = [
                InputEvent(sec, usec, ec.EV_ABS, ec.ABS_Y, raw),
                InputEvent(sec, usec, ec.EV_SYN, ec.SYN_REPORT, 0),
            ]
            self.participant.feed("stick", events)

    def stop(self) -> None:
        self._commands.put(None)
        self._thread.join(2.0)


@contextlib.contextmanager
def _stalled_state(runtime: Any, stall_s: float) -> Iterator[None]:
    """Make every live-state push block its event loop for ``stall_s`` (0: as it is)."""
    if stall_s <= 0:
        yield
        return
    original = runtime.state

    def blocking_state() -> dict[str, Any]:
        time.sleep(stall_s)  # a blocking call on the event loop, as the view pipe once was
        return dict(original())

    runtime.__dict__["state"] = blocking_state
    try:
        yield
    finally:
        runtime.__dict__.pop("state", None)


def _tcp_x(runtime: Any) -> float:
    s = runtime.service.loop.latest
    return math.nan if s is None else float(s.p_tcp[0])


def _wait_at_rest(runtime: Any, timeout_s: float = 5.0) -> None:
    loop = runtime.service.loop
    t_end = time.monotonic() + timeout_s
    still_since = None
    while time.monotonic() < t_end:
        s = loop.latest
        speed = math.inf if s is None else float(np.linalg.norm(s.v_measured))
        if speed < REST_SPEED_M_S:
            still_since = still_since or time.monotonic()
            if time.monotonic() - still_since >= _REST_HOLD_S:
                return
        else:
            still_since = None
        time.sleep(0.02)


@dataclass
class Measured:
    """What :func:`measure_steps` saw: one dict of stamps per step (loop clock, s; NaN
    where a stage was not seen), and how well the pages' clocks were aligned."""

    records: list[dict[str, float]]
    incomplete_steps: int
    loop_hz: float
    #: The largest half round trip of the pages' clock alignments (s): a page's stamp
    #: is on the loop's clock to within this.
    clock_uncertainty_s: float
    #: Each page's offset (page minus loop, s) at the start and at the end.
    clock_offsets_s: dict[str, tuple[float, float]] = field(default_factory=dict)


def bench_latency(
    *,
    robot: RobotChoice = "twin",
    input_name: InputChoice = "page",
    steps: int = 20,
    stall_ms: float = 0.0,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run ``steps`` stick steps through the whole service; the latency report (see module)."""
    m = measure_steps(
        robot=robot, input_name=input_name, steps=steps, stall_ms=stall_ms, progress=progress
    )
    return latency_figures(
        robot,
        input_name,
        m.records,
        stall_ms=stall_ms,
        loop_hz=m.loop_hz,
        incomplete_steps=m.incomplete_steps,
        clock_uncertainty_ms=round(m.clock_uncertainty_s * 1e3, 3),
    )


def measure_steps(
    *,
    robot: RobotChoice = "twin",
    input_name: InputChoice = "page",
    steps: int = 20,
    stall_ms: float = 0.0,
    progress: Callable[[str], None] | None = None,
    browser: Browser | None = None,
) -> Measured:
    """Start the service on ``robot``, open the pages (in ``browser``, or a headless
    Chromium of its own) and time ``steps`` stick steps from ``input_name``."""
    from playwright.sync_api import sync_playwright  # noqa: PLC0415 (a dev dependency)

    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if robot not in ("twin", "gen3-emulator"):
        raise ValueError(f"robot must be twin or gen3-emulator, got {robot!r}")
    if input_name not in ("page", "server"):
        raise ValueError(f"input must be page or server, got {input_name!r}")
    if not (math.isfinite(stall_ms) and stall_ms >= 0):
        raise ValueError(f"stall_ms must be >= 0, got {stall_ms}")
    if input_name == "server":
        from backend.runtime import check_server_input  # noqa: PLC0415

        check_server_input()
    chromium = chromium_path()
    if browser is None and chromium is None:
        raise LatencyBenchError("Chromium is not installed: apt-get install -y chromium")
    with contextlib.ExitStack() as stack:
        if browser is None:
            pw = stack.enter_context(sync_playwright())
            browser = pw.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
            stack.callback(browser.close)
        return _measure(stack, browser, robot, input_name, steps, stall_ms, progress)


def _measure(
    stack: contextlib.ExitStack,
    browser: Browser,
    robot: RobotChoice,
    input_name: InputChoice,
    steps: int,
    stall_ms: float,
    progress: Callable[[str], None] | None,
) -> Measured:
    from backend.config import Settings  # noqa: PLC0415

    say = progress or (lambda _msg: None)
    root = Path(tempfile.mkdtemp(prefix="soalab-bench-latency-"))
    stack.callback(shutil.rmtree, root, ignore_errors=True)
    port, viser_port, viser_experimenter_port = free_ports(3)
    settings = Settings(
        data_dir=root / "data",
        port=port,
        viser_port=viser_port,
        viser_experimenter_port=viser_experimenter_port,
        robot=robot,
        input="page",  # server input: the synthetic stick below feeds the same hub
    )
    say(f"starting the service on the {robot} (data in {root})")
    service = _Service(settings)
    runtime = service.start()
    stack.callback(service.stop)
    clock_now = runtime.service.clock.now
    probe = StepProbe(runtime.service.hub.latest_receipt, clock_now)
    runtime.service.add_tick_listener(probe.on_tick)
    records: list[dict[str, float]] = []
    missing = 0
    stack.enter_context(_stalled_state(runtime, stall_ms / 1e3))
    display_ctx = browser.new_context(viewport=DISPLAY_VIEWPORT)
    stack.callback(display_ctx.close)
    display_ctx.add_init_script(DISPLAY_PROBE)
    display = display_ctx.new_page()
    display.goto(f"http://127.0.0.1:{runtime.viser_port}/", timeout=_PAGE_LOAD_TIMEOUT_MS)
    worker = _display_worker(display)
    panel = None
    stick: _ServerStick | None = None
    if input_name == "page":
        panel_ctx = browser.new_context(viewport={"width": 1024, "height": 700})
        stack.callback(panel_ctx.close)
        panel_ctx.add_init_script(STEP_PAD)
        panel = panel_ctx.new_page()
        panel.goto(service.base_url + "/", timeout=_PAGE_LOAD_TIMEOUT_MS)
        panel.wait_for_function("window.soaDriver && window.soaDriver.isDriver", timeout=60_000)
        panel.bring_to_front()
    else:
        stick = _ServerStick(runtime)
        stack.callback(stick.stop)
    # The loop passes input on only in a trial: one with alpha fixed at 0 (the user
    # alone moves the arm), aborted at the end so that it never counts.
    with httpx.Client(base_url=service.base_url, timeout=30.0) as api:
        api.post(
            "/api/trials",
            json={"task": "cylinder", "goal": "far", "alpha_mode": "fixed", "alpha": 0.0},
        ).raise_for_status()
    pages = {"worker": worker, "display": display}
    if panel is not None:
        pages["panel"] = panel
    offsets = {name: _page_offset_s(page, clock_now) for name, page in pages.items()}

    def set_stick(y: float) -> None:
        if panel is not None:
            panel.evaluate(f"window.__setStick({y})")
        elif stick is not None:
            stick.set_stick(y)

    say(f"{steps} steps from rest, input {input_name}")
    _wait_at_rest(runtime)
    x_home = _tcp_x(runtime)
    sign = 1.0  # the stick's y that moves the TCP forward (+x), as found on the way
    for i in range(steps):
        time.sleep(_REST_MIN_S)
        _wait_at_rest(runtime)
        # Toward where the steps started: the arm never drifts to the workspace's edge.
        forward = 1.0 if _tcp_x(runtime) <= x_home else -1.0
        display.evaluate("window.__lat.arm()")
        worker.evaluate("self.__lat.arm()")
        probe.arm()
        set_stick(sign * forward * STEP_DEFLECTION)
        stamps = probe.wait(5.0)
        moved_ms = _poll(lambda: worker.evaluate("self.__lat.moved"), _DISPLAY_TIMEOUT_S)
        read_ms = panel.evaluate("window.__step.read") if panel is not None else None
        set_stick(0.0)
        with contextlib.suppress(Exception):
            display.wait_for_function(
                "window.__lat.drawn !== null", timeout=_DISPLAY_TIMEOUT_S * 1e3
            )
        if stamps is not None and stamps.v_sent_base_m_s[0] * forward < 0:
            sign = -sign
        page = {"moved": moved_ms, "drawn": display.evaluate("window.__lat.drawn")}
        record = _record(
            stamps,
            page,
            offsets["worker"][0],
            offsets["display"][0],
            read_ms,
            offsets["panel"][0] if panel is not None else 0.0,
            page_input=input_name == "page",
        )
        if stamps is None or page["moved"] is None:
            missing += 1
        records.append(record)
        log.info("step %d stamps (loop clock, s): %s", i + 1, record)
        say(
            f"step {i + 1}/{steps}: end to end "
            f"{(record['display'] - record['read']) * 1e3:.1f} ms, drawn "
            f"{(record['drawn'] - record['read']) * 1e3:.1f} ms"
        )
    offsets_after = {name: _page_offset_s(page, clock_now) for name, page in pages.items()}
    with httpx.Client(base_url=service.base_url, timeout=30.0) as api:
        api.post("/api/trials/current/stop", json={"status": "aborted"})
    return Measured(
        records=records,
        incomplete_steps=missing,
        loop_hz=float(runtime.service.loop.config.rate_hz),
        clock_uncertainty_s=max(u for _, u in [*offsets.values(), *offsets_after.values()]),
        clock_offsets_s={n: (offsets[n][0], offsets_after[n][0]) for n in offsets},
    )


def _record(
    stamps: StepStamps | None,
    page: dict[str, float | None],
    worker_offset_s: float,
    display_offset_s: float,
    read_ms: float | None,
    panel_offset_s: float,
    *,
    page_input: bool,
) -> dict[str, float]:
    """One step's stamps on the loop's clock (s; NaN where a stage was not seen)."""
    nan = math.nan

    def from_page(ms: float | None, offset_s: float) -> float:
        return nan if ms is None else ms / 1e3 - offset_s

    if stamps is None:
        service = dict.fromkeys(("received", "used", "sent", "responds", "source"), nan)
    else:
        service = {
            # A page's message is stamped as it is read off the socket: its t_read.
            "received": stamps.t_source_read if page_input else stamps.t_hub_received,
            "used": stamps.t_used,
            "sent": stamps.t_sent,
            "responds": stamps.t_robot_responds,
            "source": stamps.t_source_read,
        }
    read = from_page(read_ms, panel_offset_s) if page_input else service["source"]
    return {
        "read": read,
        "received": service["received"],
        "used": service["used"],
        "sent": service["sent"],
        "responds": service["responds"],
        "display": from_page(page.get("moved"), worker_offset_s),
        "drawn": from_page(page.get("drawn"), display_offset_s),
    }
