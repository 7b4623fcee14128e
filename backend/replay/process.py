"""The replay the panel opens: ``soalab replay`` run by the service, one at a time.

The panel's "Replay" action asks the service (``POST /api/replay``) for one
recorded trial, or two side by side; :class:`ReplayProcess` starts ``soalab
replay`` on them in a child process (its viser page on a free loopback port,
read from the study database the service writes), waits until the page is up
and keeps it until the next replay replaces it or the service stops. The page
is relayed behind the experimenter's login at ``/view/replay/``
(``backend.api.views``).

A child process, not a thread: the replay's player poses meshes at 30 frames a
second, which in the service's process would share the interpreter with the
control loop. It runs under the normal scheduler (never the service threads'
real-time one) and at a lower priority (``REPLAY_NICE``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Final

from backend.control.realtime import normal_priority

log = logging.getLogger(__name__)

#: How long a replay may take to load its trials and open its page (s): a long trial on a
#: loaded two-core machine reads a few hundred thousand samples and builds the twin's scene.
START_TIMEOUT_S: Final = 120.0
#: Niceness added to the replay's process: the service and the live views come first.
REPLAY_NICE: Final = 5
_READY = re.compile(r"replay on http://[^:/\s]+:(\d+)")


class ReplayStartError(RuntimeError):
    """The replay could not start; the message is the replay's own (``no trial 99 in ...``)."""


class ReplayProcess:
    """The panel's current replay: at most one ``soalab replay`` child at a time."""

    def __init__(self, database_url: str, data_dir: Path) -> None:
        self._database_url = database_url
        self._data_dir = data_dir
        self._lock = threading.Lock()
        self._proc: subprocess.Popen[str] | None = None
        self._port: int | None = None
        self._trial_ids: tuple[int, ...] = ()

    @property
    def port(self) -> int | None:
        """The running replay page's loopback port, or None when no replay runs."""
        with self._lock:
            if self._proc is not None and self._proc.poll() is None:
                return self._port
            return None

    @property
    def trial_ids(self) -> tuple[int, ...]:
        """The trials the running replay shows (empty when none runs)."""
        return self._trial_ids if self.port is not None else ()

    def open(self, trial_ids: Sequence[int]) -> int:
        """Replace the current replay with one of ``trial_ids``; its page's port.

        Blocks until the page is up (at most :data:`START_TIMEOUT_S`); raises
        :class:`ReplayStartError` with the replay's message when it cannot start.
        """
        ids = tuple(int(n) for n in trial_ids)
        if not 1 <= len(ids) <= 2:
            raise ValueError(f"give one trial, or two side by side; got {len(ids)}")
        with self._lock:
            self._stop_locked()
            cmd = [sys.executable, "-m", "backend.cli", "replay", "--data-dir", str(self._data_dir)]
            for n in ids:
                cmd += ["--trial", str(n)]
            cmd += ["--host", "127.0.0.1", "--port", "0"]
            env = {**os.environ, "SOALAB_DATABASE_URL": self._database_url}
            # A service thread runs under SCHED_FIFO: the child must not inherit it.
            with normal_priority():
                proc = subprocess.Popen(
                    ["nice", "-n", str(REPLAY_NICE), *cmd],
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                    env=env,
                )
            assert proc.stdout is not None and proc.stderr is not None
            errors: deque[str] = deque(maxlen=20)
            threading.Thread(
                target=_drain, args=(proc.stderr, errors), name="replay-stderr", daemon=True
            ).start()
            port = _wait_ready(proc, proc.stdout, errors)
            threading.Thread(
                target=_drain, args=(proc.stdout, None), name="replay-stdout", daemon=True
            ).start()
            self._proc, self._port, self._trial_ids = proc, port, ids
            log.info("replay of trial %s on port %d", " and ".join(map(str, ids)), port)
            return port

    def stop(self) -> None:
        """Stop the current replay, if any (idempotent)."""
        with self._lock:
            self._stop_locked()

    def _stop_locked(self) -> None:
        proc, self._proc, self._port, self._trial_ids = self._proc, None, None, ()
        if proc is None:
            return
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5.0)


def _drain(stream: IO[str], keep: deque[str] | None) -> None:
    with contextlib.suppress(ValueError, OSError):
        for line in stream:
            if keep is not None:
                keep.append(line.rstrip())


def _wait_ready(proc: subprocess.Popen[str], stdout: IO[str], errors: deque[str]) -> int:
    """Read the replay's stdout until it names its page's port; raise if it ends first."""
    found: list[int] = []

    def read() -> None:
        for line in stdout:
            m = _READY.search(line)
            if m:
                found.append(int(m.group(1)))
                return

    reader = threading.Thread(target=read, name="replay-start", daemon=True)
    reader.start()
    reader.join(START_TIMEOUT_S)
    if found:
        return found[0]
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=5.0)
        raise ReplayStartError(f"the replay did not open its page within {START_TIMEOUT_S:g} s")
    proc.wait(timeout=5.0)
    time.sleep(0.05)  # the stderr reader's last lines
    problem = next(
        (e.removeprefix("soalab: error: ") for e in reversed(errors) if "error" in e),
        errors[-1] if errors else f"exit code {proc.returncode}",
    )
    raise ReplayStartError(problem)
