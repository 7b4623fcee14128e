"""The web side's load for ``soalab bench serve --stress``, and the machine's own wake-up misses.

``WebStress`` runs, on threads of the bench's process (never the service's), for as
long as it is open:

- ``bodies``: 80 MB request bodies, one after another: with their length announced
  and no credentials (a tablet's answers with a wrong token), and sent in chunks with
  no length (an experimenter's route, with a bearer header), so the service must
  count the bytes as they come;
- ``export``: the panel's export (``GET /api/export``) of the whole database, read
  to the end and dropped, again and again;
- ``pages``: 20 experimenter pages as the panel and the study page poll: each holds
  the input WebSocket open (reading the state it pushes, sending no input) and asks
  for the trial list every 2 s, the participant list every 5 s and the live state
  every second;
- ``fuzz``: random methods, paths and bodies built from the service's OpenAPI
  document (path parameters random, JSON bodies random), plus paths that exist in
  no document. Routes that legitimately end or disturb the running trial (stop,
  e-stop, scene reset, loop-stats reset, a new trial, the input switch, session
  actions) are left out: the point is the load, not a valid stop.

Each part counts what it got back (status codes, errors); a 5xx is the service's
fault and shows in the figures.

``wakeup_probe`` is a ``cyclictest``-like baseline: a thread of its own process
sleeping to 500 Hz deadlines (at the control thread's SCHED_FIFO priority where
the OS allows it), counting the deadlines it could not wake up for by the next
one, as the loop counts its missed ticks. Run beside a trial it shows what the
machine alone misses in the same time. ``cyclictest`` itself is used instead when
it is on PATH.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import random
import re
import shutil
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from typing import Any

import httpx
from websockets.asyncio.client import connect

#: One large body (80 MB of JSON-looking bytes), as the issue's attacker sent.
BIG_BODY_BYTES = 80 * 1000 * 1000
#: Pages polling like the panel.
PAGES = 20
#: Routes the fuzzer leaves alone: they end or disturb the running trial, or are the
#: export's own part of the load (method, path template).
FUZZ_SKIP = {
    ("POST", "/api/trials"),
    ("POST", "/api/trials/current/stop"),
    ("POST", "/api/estop"),
    ("POST", "/api/estop/release"),
    ("POST", "/api/scene/reset"),
    ("POST", "/api/robot/clear-faults"),
    ("POST", "/api/loop-stats/reset"),
    ("PUT", "/api/input"),
    ("PUT", "/api/gamepad-mappings"),
    ("POST", "/api/sessions/{session_id}/actions"),
    ("GET", "/api/export"),
    ("GET", "/api/analysis"),
    ("POST", "/api/logout"),
    ("POST", "/api/login"),
}


def _status_key(code: int) -> str:
    return f"{code // 100}xx" if code >= 400 else str(code)


class WebStress:
    """The web side's load on the service at ``base_url`` while the context is open."""

    def __init__(self, base_url: str, *, seed: int = 0) -> None:
        self.base_url = base_url
        self.seed = seed
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self.counts: dict[str, Counter[str]] = {
            "bodies": Counter(),
            "export": Counter(),
            "pages": Counter(),
            "fuzz": Counter(),
        }
        self.export_s: list[float] = []
        self.export_bytes = 0
        self.body_s: list[float] = []
        self.server_errors: list[str] = []

    def _count(self, part: str, key: str, n: int = 1) -> None:
        with self._lock:
            self.counts[part][key] += n

    def __enter__(self) -> WebStress:
        for name, target in (
            ("bodies", self._bodies),
            ("export", self._export),
            ("pages", self._pages),
            ("fuzz", self._fuzz),
        ):
            thread = threading.Thread(target=target, name=f"stress-{name}", daemon=True)
            thread.start()
            self._threads.append(thread)
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(30.0)

    # -- 80 MB bodies --------------------------------------------------------------------

    def _bodies(self) -> None:
        body = b'{"answers": [' + b"1," * ((BIG_BODY_BYTES - 20) // 2) + b"1]}"
        chunk = 1 << 20

        def chunks() -> Iterator[bytes]:
            for i in range(0, len(body), chunk):
                if self._stop.is_set():
                    return
                yield body[i : i + chunk]

        with httpx.Client(base_url=self.base_url, timeout=30.0) as client:
            unauthenticated = True
            while not self._stop.is_set():
                t0 = time.perf_counter()
                try:
                    if unauthenticated:
                        r = client.post(
                            "/api/tablet/1/answers",
                            content=body,
                            headers={
                                "Authorization": "Bearer not-the-token",
                                "Content-Type": "application/json",
                            },
                        )
                        kind = "unauthenticated"
                    else:
                        r = client.post(
                            "/api/participants",
                            content=chunks(),
                            headers={
                                "Authorization": "Bearer experimenter",
                                "Content-Type": "application/json",
                            },
                        )
                        kind = "chunked"
                    self._count("bodies", f"{kind} {r.status_code}")
                    if r.status_code >= 500:
                        self.server_errors.append(f"body {kind}: {r.status_code}")
                except httpx.HTTPError as exc:
                    # The service answers 413 and closes: the rest of the body cannot be sent.
                    kind = "unauthenticated" if unauthenticated else "chunked"
                    self._count("bodies", f"{kind} closed ({type(exc).__name__})")
                self.body_s.append(time.perf_counter() - t0)
                unauthenticated = not unauthenticated

    # -- the export ----------------------------------------------------------------------

    def _export(self) -> None:
        with httpx.Client(base_url=self.base_url, timeout=600.0) as client:
            while not self._stop.is_set():
                t0 = time.perf_counter()
                self._count("export", "requests sent")
                try:
                    with client.stream("GET", "/api/export") as r:
                        n = 0
                        for block in r.iter_bytes(1 << 20):
                            n += len(block)
                            if self._stop.is_set():
                                break
                        else:
                            self.export_s.append(time.perf_counter() - t0)
                        self.export_bytes += n
                        self._count("export", str(r.status_code))
                        if r.status_code >= 500:
                            self.server_errors.append(f"export: {r.status_code}")
                except httpx.HTTPError as exc:
                    self._count("export", f"error ({type(exc).__name__})")

    # -- 20 polling pages ----------------------------------------------------------------

    def _pages(self) -> None:
        asyncio.run(self._pages_async())

    async def _pages_async(self) -> None:
        ws_url = self.base_url.replace("http://", "ws://", 1) + "/ws/input?name=poller"
        async with httpx.AsyncClient(base_url=self.base_url, timeout=30.0) as client:

            async def poll(path: str, period_s: float) -> None:
                while not self._stop.is_set():
                    try:
                        r = await client.get(path)
                        self._count("pages", f"GET {r.status_code}")
                    except httpx.HTTPError as exc:
                        self._count("pages", f"GET error ({type(exc).__name__})")
                    await asyncio.sleep(period_s)

            async def socket() -> None:
                while not self._stop.is_set():
                    try:
                        async with connect(ws_url, open_timeout=30.0, compression=None) as ws:
                            self._count("pages", "ws connected")
                            while not self._stop.is_set():
                                with contextlib.suppress(TimeoutError):
                                    await asyncio.wait_for(ws.recv(), 0.5)
                                    self._count("pages", "ws state messages")
                    except Exception as exc:  # counted; the page reconnects
                        self._count("pages", f"ws error ({type(exc).__name__})")
                        await asyncio.sleep(1.0)

            tasks = []
            for _ in range(PAGES):
                tasks += [
                    asyncio.create_task(socket()),
                    asyncio.create_task(poll("/api/trials?limit=15", 2.0)),
                    asyncio.create_task(poll("/api/participants", 5.0)),
                    asyncio.create_task(poll("/api/state", 1.0)),
                ]
            await asyncio.gather(*tasks)

    # -- the fuzzer ----------------------------------------------------------------------

    def _fuzz(self) -> None:
        rng = random.Random(self.seed)
        with httpx.Client(base_url=self.base_url, timeout=30.0) as client:
            try:
                spec = client.get("/openapi.json").json()
            except (httpx.HTTPError, ValueError):
                self._count("fuzz", "no OpenAPI document")
                return
            routes = [
                (method.upper(), path)
                for path, ops in spec.get("paths", {}).items()
                for method in ops
                if (method.upper(), path) not in FUZZ_SKIP
            ]
            methods = ["GET", "POST", "PUT", "DELETE", "PATCH"]
            while not self._stop.is_set():
                if rng.random() < 0.15:
                    method = rng.choice(methods)
                    path = "/api/" + "/".join(_word(rng) for _ in range(rng.randint(1, 3)))
                else:
                    method, template = rng.choice(routes)
                    if rng.random() < 0.1:
                        method = rng.choice(methods)
                    path = re.sub(r"\{[^}]+\}", lambda _m: _param(rng), template)
                    if (method, template) in FUZZ_SKIP:
                        continue
                kwargs: dict[str, Any] = {}
                if method in ("POST", "PUT", "PATCH") and rng.random() < 0.9:
                    kwargs["content"] = json.dumps(_value(rng, 3), allow_nan=True)
                    kwargs["headers"] = {"Content-Type": "application/json"}
                try:
                    r = client.request(method, path, **kwargs)
                    self._count("fuzz", _status_key(r.status_code))
                    if r.status_code >= 500:
                        self.server_errors.append(f"fuzz {method} {path}: {r.status_code}")
                except httpx.HTTPError as exc:
                    self._count("fuzz", f"error ({type(exc).__name__})")

    def figures(self) -> dict[str, Any]:
        """What each part sent and got back."""
        with self._lock:
            counts = {part: dict(sorted(c.items())) for part, c in self.counts.items()}
        return {
            **counts,
            "body_s_max": max(self.body_s, default=None),
            "exports_completed": len(self.export_s),
            "export_s": min(self.export_s, default=None),
            "export_mb_read": self.export_bytes / 1e6,
            "server_errors": self.server_errors[:20],
            "server_errors_count": len(self.server_errors),
        }


def _word(rng: random.Random) -> str:
    return "".join(rng.choice("abcdefghijklmnopqrstuvwxyz-_%.0123456789") for _ in range(6))


def _param(rng: random.Random) -> str:
    return rng.choice(
        [str(rng.randint(-5, 5)), str(rng.randint(0, 10**12)), _word(rng), "current", "%00", ""]
    )


def _value(rng: random.Random, depth: int) -> Any:
    kind = rng.randrange(6 if depth > 0 else 4)
    if kind == 4:
        return [_value(rng, depth - 1) for _ in range(rng.randint(0, 4))]
    if kind == 5:
        keys = ["task", "goal", "status", "code", "name", "alpha", "answers", "reason"]
        keys.append(_word(rng))
        return {rng.choice(keys): _value(rng, depth - 1) for _ in range(rng.randint(0, 4))}
    scalars: list[Any] = [
        None,
        rng.random() < 0.5,
        rng.randint(-(10**6), 10**6),
        rng.choice([0.5, -1e308, math.inf, math.nan, 1e-9]),
        _word(rng),
    ]
    return rng.choice(scalars)


# -- the machine's own wake-up misses ---------------------------------------------------


def wakeup_probe(seconds: float, rate_hz: float = 500.0) -> dict[str, Any]:
    """Sleep to ``rate_hz`` deadlines for ``seconds`` on this thread; the wake-ups missed.

    A deadline counts as missed when the thread woke after the next one, as the
    loop counts a missed tick (then skips to the next deadline). Runs under the
    control thread's SCHED_FIFO priority where allowed, and sleeps only (no spin).
    """
    from backend.control.loop import RealTimeClock  # noqa: PLC0415
    from backend.control.realtime import raise_thread_priority  # noqa: PLC0415
    from backend.stats import percentiles  # noqa: PLC0415

    fifo = raise_thread_priority()
    clock = RealTimeClock(spin_s=0.0)
    period = 1.0 / rate_hz
    n_window = math.ceil(seconds * rate_hz)
    start = clock.now()
    n = missed = wakeups = 0
    late_us: list[float] = []
    while n < n_window:
        deadline = start + n * period
        clock.sleep_until(deadline)
        late = clock.now() - deadline
        wakeups += 1
        late_us.append(late * 1e6)
        skipped = int(late // period) if late >= period else 0
        missed += min(skipped, n_window - n)
        n += 1 + skipped
    return {
        "tool": "python wake-up probe",
        "sched_fifo": fifo,
        "seconds": seconds,
        "rate_hz": rate_hz,
        "wakeups": wakeups,
        "missed_wakeups": missed,
        "wakeup_latency_us": percentiles(late_us, 50, 99, with_max=True),
    }


def _cyclictest(seconds: float, rate_hz: float) -> dict[str, Any]:
    """``cyclictest`` for ``seconds`` at ``rate_hz`` (SCHED_FIFO 50, histogram in µs)."""
    interval_us = round(1e6 / rate_hz)
    out = subprocess.run(
        [
            "cyclictest",
            "-q",
            "-m",
            "-p",
            "50",
            "-i",
            str(interval_us),
            "-D",
            f"{max(1, round(seconds))}",
            "-h",
            str(4 * interval_us),
        ],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    hist: dict[int, int] = {}
    overflows = 0
    maximum: float | None = None
    for line in out.splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[0].isdigit() and parts[1].isdigit():
            hist[int(parts[0])] = int(parts[1])
        elif line.startswith("# Histogram Overflows:") and parts[-1].isdigit():
            overflows = int(parts[-1])
        elif line.startswith("# Max Latencies:") and parts[-1].isdigit():
            maximum = float(parts[-1])
    over = sum(c for us, c in hist.items() if us >= interval_us) + overflows
    return {
        "tool": "cyclictest",
        "seconds": seconds,
        "rate_hz": rate_hz,
        "wakeups": sum(hist.values()) + overflows,
        "missed_wakeups": over,
        "wakeup_latency_us": {"max": maximum},
    }


class MachineBaseline:
    """``wakeup_probe`` (or ``cyclictest``) in a process of its own, for ``seconds``."""

    def __init__(self, seconds: float, rate_hz: float = 500.0) -> None:
        self.seconds = seconds
        self.rate_hz = rate_hz
        self._proc: subprocess.Popen[str] | None = None

    def start(self) -> MachineBaseline:
        """Start measuring now."""
        self._proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "backend.bench_stress",
                str(self.seconds),
                str(self.rate_hz),
                "cyclictest" if shutil.which("cyclictest") else "probe",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        return self

    def result(self) -> dict[str, Any]:
        """Wait for the measurement; its figures (or why there are none)."""
        if self._proc is None:
            raise RuntimeError("MachineBaseline.start was not called")
        try:
            out, _ = self._proc.communicate(timeout=self.seconds + 60.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.communicate()
            return {"error": "the wake-up probe did not finish"}
        lines = out.strip().splitlines()
        if self._proc.returncode != 0 or not lines:
            return {"error": f"the wake-up probe exited with {self._proc.returncode}"}
        result: dict[str, Any] = json.loads(lines[-1])
        return result


def _main(argv: list[str]) -> int:
    seconds, rate_hz = float(argv[0]), float(argv[1])
    tool = argv[2] if len(argv) > 2 else "probe"
    figures = (
        _cyclictest(seconds, rate_hz) if tool == "cyclictest" else wakeup_probe(seconds, rate_hz)
    )
    print(json.dumps(figures, allow_nan=True))
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
