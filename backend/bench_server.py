"""The whole service under a realistic load: ``soalab bench serve``.

Starts ``soalab serve`` as its own process (as a lab runs it), opens the
experimenter panel and the participant display in headless Chromium (Debian's,
via Playwright), drives a recorded trial from the panel with a joystick
injected into the page (the Gamepad API overridden, the stick and dial moving
all the time), and reads the server's own figures: loop period jitter and
missed ticks, WebSocket receipt-to-use latency, 3D view frame times, and
whether every tick of the trial was stored.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import httpx

from backend.chromium import find_chromium

if TYPE_CHECKING:
    from playwright.sync_api import Page

#: Flags for headless Chromium here; swiftshader gives viser's WebGL a software renderer.
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]

#: How much of the server's log a failed bench prints (lines).
SERVER_LOG_TAIL_LINES = 60

#: A joystick that keeps moving: the stick circles, the throttle (dial) sweeps.
MOVING_PAD = """
window.__pad = {
  id: "Logitech Extreme 3D (Vendor: 046d Product: c215)", index: 0, connected: true,
  mapping: "", timestamp: 0, axes: [0, 0, 0, 0],
  buttons: Array.from({length: 12}, () => ({pressed: false, touched: false, value: 0})),
};
Navigator.prototype.getGamepads = function () { return [window.__pad, null, null, null]; };
setInterval(() => {
  const t = performance.now() / 1000;
  window.__pad.axes = [0.8 * Math.sin(t), -0.8 * Math.cos(t), 0.5 * Math.sin(0.7 * t),
                       Math.sin(0.25 * t)];
  window.__pad.timestamp += 1;
}, 16);
"""


def free_ports(n: int) -> list[int]:
    """``n`` distinct TCP ports nobody listens on right now.

    All ``n`` sockets stay bound until every port is known: asking one at a time lets the
    kernel hand the same port out twice, and the service refuses equal ports.
    """
    with contextlib.ExitStack() as stack:
        socks = [stack.enter_context(socket.socket()) for _ in range(n)]
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [int(s.getsockname()[1]) for s in socks]


def chromium_path() -> str | None:
    """A Chromium on PATH or Playwright's own, if there is one (``backend.chromium``)."""
    return find_chromium()


@dataclass
class ServerProcess:
    """One ``soalab serve`` process on free ports."""

    proc: subprocess.Popen[bytes]
    base_url: str
    data_dir: Path
    log_path: Path
    viser_port: int
    viser_experimenter_port: int
    log_file: IO[bytes] | None = None

    def api(self) -> httpx.Client:
        """An HTTP client for its API."""
        return httpx.Client(base_url=self.base_url, timeout=10.0)

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 20.0) -> int:
        """Send ``sig`` and wait; returns the exit status."""
        try:
            if self.proc.poll() is None:
                self.proc.send_signal(sig)
                try:
                    self.proc.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(5)
                    raise
            return int(self.proc.returncode)
        finally:
            self.close_log()

    def close_log(self) -> None:
        """Close our handle on its log file."""
        if self.log_file is not None:
            self.log_file.close()
            self.log_file = None

    def log(self) -> str:
        """What it printed so far."""
        return self.log_path.read_text(errors="replace")


def start_server(
    data_dir: Path, log_path: Path, *, timeout_s: float = 90.0, env: dict[str, str] | None = None
) -> ServerProcess:
    """Start ``soalab serve`` on free ports and wait until its health check answers."""
    port, viser_port, viser_exp_port = free_ports(3)
    full_env = {
        **os.environ,
        "SOALAB_VISER_PORT": str(viser_port),
        "SOALAB_VISER_EXPERIMENTER_PORT": str(viser_exp_port),
        **(env or {}),
    }
    log = log_path.open("ab")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "backend.cli",
            "serve",
            "--port",
            str(port),
            "--data-dir",
            str(data_dir),
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=full_env,
    )
    server = ServerProcess(
        proc, f"http://127.0.0.1:{port}", data_dir, log_path, viser_port, viser_exp_port, log
    )
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            server.close_log()
            raise RuntimeError(f"server exited with {proc.returncode}:\n{server.log()}")
        try:
            health = httpx.get(server.base_url + "/api/health", timeout=1.0)
            if health.status_code == 200 and health.json()["loop_hz"]:
                body = health.json()
                server.viser_port = body["viser_port"]
                server.viser_experimenter_port = body["viser_experimenter_port"]
                return server
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    server.stop(signal.SIGKILL)
    raise RuntimeError(f"server did not answer within {timeout_s} s:\n{server.log()}")


def bench_serve(
    seconds: float = 30.0,
    *,
    progress: Callable[[str], None] | None = None,
    stress: bool = False,
    export_samples: int = 10_000_000,
    control_in_process: bool = False,
) -> dict[str, Any]:
    """Run one recorded trial for ``seconds`` with the panel and the participant display open.

    With ``stress`` two trials run on the same service, one after the other: one
    as without it, then one while the web side is under ``WebStress``'s load (80
    MB bodies, the export of a database holding ``export_samples`` samples, 20
    polling pages, a fuzzer). The database is seeded before the service starts, by
    bulk-inserting synthetic sample rows (``backend.storage.bench.make_sample_db``)
    into the bench's own temporary data folder. Returns ``{"unstressed": ...,
    "stressed": ...}``, each holding what a run without ``stress`` returns.
    Every run carries ``machine_baseline``: the wake-up misses a probe of its
    own (``cyclictest`` where installed) saw on the machine in the same window.
    ``control_in_process`` serves with the loop in the web server's process
    (``soalab serve --control-in-process``), for the comparison.
    """
    from playwright.sync_api import sync_playwright  # noqa: PLC0415 (a dev dependency)

    say = progress or (lambda _msg: None)
    chromium = chromium_path()
    if chromium is None:
        raise RuntimeError("Chromium is not installed: apt-get install -y chromium")
    root = Path(tempfile.mkdtemp(prefix="soalab-bench-serve-"))
    data_dir = root / "data"
    seeded: int | None = None
    if stress:
        from backend.storage.bench import make_sample_db  # noqa: PLC0415

        data_dir.mkdir(parents=True)
        say(f"seeding the database with {export_samples:,} synthetic samples")
        seed_s = make_sample_db(data_dir / "soalab.db", export_samples)
        seeded = export_samples
        say(f"seeded in {seed_s:.0f} s")
    say(f"starting soalab serve (data in {root})")
    env = {"SOALAB_CONTROL_PROCESS": "0"} if control_in_process else None
    server = start_server(data_dir, root / "server.log", env=env)
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
            panel_ctx = browser.new_context(viewport={"width": 1280, "height": 800})
            panel_ctx.add_init_script(MOVING_PAD)
            panel = panel_ctx.new_page()
            panel.goto(server.base_url + "/")
            panel.wait_for_function("window.soaDriver && window.soaDriver.isDriver", timeout=30_000)
            display_ctx = browser.new_context(viewport={"width": 1280, "height": 800})
            display = display_ctx.new_page()
            display.goto(f"http://127.0.0.1:{server.viser_port}/")
            # In the page's own world: the display's page is busy drawing (software WebGL),
            # and a locator's wait, in a world of Playwright's own, sometimes never got a turn.
            display.wait_for_function(
                "document.querySelector('[data-testid=alpha-percent]') !== null",
                timeout=60_000,
            )
            panel.bring_to_front()
            if not stress:
                figures = _one_trial(server, panel, seconds, say, stressed=False)
            else:
                figures = {
                    "unstressed": _one_trial(server, panel, seconds, say, stressed=False),
                    "stressed": _one_trial(server, panel, seconds, say, stressed=True),
                }
                figures["stressed"]["stress"]["database_samples"] = seeded
            browser.close()
        return figures
    except BaseException:
        # The temporary folder goes below: what the server printed is the only clue left.
        code = server.proc.poll()
        tail = "\n".join(server.log().splitlines()[-SERVER_LOG_TAIL_LINES:])
        how = "is still running" if code is None else f"exited with {code}"
        print(f"bench serve failed; the server {how}; its log ends:\n{tail}", file=sys.stderr)
        raise
    finally:
        code = server.stop()
        say(f"server stopped with status {code}")
        shutil.rmtree(root, ignore_errors=True)


def _one_trial(
    server: ServerProcess,
    panel: Page,
    seconds: float,
    say: Callable[[str], None],
    *,
    stressed: bool,
) -> dict[str, Any]:
    """One recorded trial for ``seconds`` (under ``WebStress`` when ``stressed``); figures."""
    from backend.bench_stress import MachineBaseline, WebStress  # noqa: PLC0415

    with server.api() as api:
        sent_before = panel.evaluate("window.soaDriver.sent")
        # The moving dial is rarely at its start position: the bench is not about that check.
        trial = api.post(
            "/api/trials", json={"task": "cylinder", "goal": "far", "override_dial": True}
        )
        trial.raise_for_status()
        trial_id = trial.json()["id"]
        time.sleep(2.0)  # start-up and the trial's scene reset stay out of the window
        load = WebStress(server.base_url) if stressed else contextlib.nullcontext()
        with load:
            if stressed:
                time.sleep(1.0)  # every part of the load under way before the window opens
            _retrying(lambda: api.post("/api/loop-stats/reset")).raise_for_status()
            baseline = MachineBaseline(seconds).start()
            what = "under the web side's load" if stressed else "without load"
            say(f"trial {trial_id} running for {seconds:g} s {what}, driven from the panel")
            t0 = time.monotonic()
            time.sleep(seconds)
            stats = _retrying(lambda: api.get("/api/loop-stats", timeout=60.0)).json()
            elapsed = time.monotonic() - t0
            live = _retrying(lambda: api.get("/api/state", timeout=60.0)).json()
        machine = baseline.result()
        api.post("/api/trials/current/stop", json={"status": "ok"}).raise_for_status()
        for _ in range(100):
            row = api.get(f"/api/trials/{trial_id}").json()
            if row["status"] != "running":
                break
            time.sleep(0.1)
        sent = panel.evaluate("window.soaDriver.sent") - sent_before
    figures: dict[str, Any] = {
        "seconds": elapsed,
        "loop": stats["loop"],
        "view": stats["view"],
        "writer": stats["writer"],
        "trial": {
            "id": trial_id,
            "samples_stored": row["samples_count"],
            "status": row["status"],
        },
        "panel_inputs_sent": sent,
        "state_at_end": {"input_age_s": live.get("input_age_s"), "loop_hz": live["loop_hz"]},
        # The loop's own process (None: it ran in the web server's).
        "control_process": live.get("control_process"),
        "machine_baseline": machine,
    }
    if isinstance(load, WebStress):
        figures["stress"] = load.figures()
    return figures


def _retrying(request: Callable[[], httpx.Response]) -> httpx.Response:
    """``request()``, once more if the server had just closed the idle connection it reused
    (under the stress the bench's own thread may sit longer than the keep-alive timeout)."""
    try:
        return request()
    except httpx.RemoteProtocolError:
        return request()


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in d.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def side_by_side(figures: dict[str, Any], emit: Callable[[str], None]) -> None:
    """Write ``{"unstressed": ..., "stressed": ...}`` as one line per figure, both columns."""
    left, right = _flatten(figures["unstressed"]), _flatten(figures["stressed"])
    keys = list(left) + [k for k in right if k not in left]
    width = max(len(k) for k in keys)

    def cell(value: Any) -> str:
        if isinstance(value, float):
            return f"{value:.4g}"
        return "-" if value is None else str(value)

    emit("bench serve --stress")
    emit(f"  {'':{width}}  {'unstressed':>14}  {'stressed':>14}")
    for key in keys:
        a = cell(left[key]) if key in left else ""
        b = cell(right[key]) if key in right else ""
        emit(f"  {key:{width}}  {a:>14}  {b:>14}")
