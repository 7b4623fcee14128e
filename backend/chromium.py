"""Finding a Chromium for the browser tests and the service bench.

In order: a Chromium on ``PATH`` (Debian's ``chromium``, ``chromium-browser``,
``google-chrome``), then the one Playwright downloaded for itself; failing both,
``ensure_chromium`` runs ``playwright install chromium`` once and, if that fails too,
raises ``ChromiumMissingError`` with one message saying how to install one.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

#: Names a Chromium goes by on ``PATH``.
PATH_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")

#: How long ``playwright install chromium`` may take (it downloads ~150 MB).
INSTALL_TIMEOUT_S = 600.0

INSTALL_HINT = (
    "install one: on Debian/Ubuntu `apt-get install -y chromium`, "
    "elsewhere `uv run playwright install --with-deps chromium`"
)


class ChromiumMissingError(RuntimeError):
    """No Chromium on this machine and none could be installed."""


def playwright_chromium(python: str = sys.executable) -> str | None:
    """The Chromium Playwright downloaded for itself, if it is there."""
    # Asked in a child process: Playwright's sync API cannot nest inside a caller's own.
    probe = (
        "from playwright.sync_api import sync_playwright\n"
        "with sync_playwright() as pw: print(pw.chromium.executable_path)"
    )
    try:
        done = subprocess.run(
            [python, "-c", probe], capture_output=True, text=True, timeout=60, check=False
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    path = done.stdout.strip()
    return path if done.returncode == 0 and path and os.access(path, os.X_OK) else None


def find_chromium(python: str = sys.executable) -> str | None:
    """A Chromium on ``PATH`` or Playwright's own; ``None`` when there is neither."""
    for name in PATH_NAMES:
        if found := shutil.which(name):
            return found
    return playwright_chromium(python)


def ensure_chromium(python: str = sys.executable, timeout_s: float = INSTALL_TIMEOUT_S) -> str:
    """A Chromium's path: found, or installed with ``playwright install chromium``.

    ``python`` is the interpreter whose Playwright is asked and used to install.
    """
    if found := find_chromium(python):
        return found
    cmd = [python, "-m", "playwright", "install", "chromium"]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)
        why = (done.stderr or done.stdout).strip().splitlines()[:1] if done.returncode else []
    except (OSError, subprocess.TimeoutExpired) as exc:
        why = [str(exc)]
    if found := playwright_chromium(python):
        return found
    reason = why[0] if why else "it finished but left no browser"
    raise ChromiumMissingError(
        f"Chromium is needed and none was found (PATH: {', '.join(PATH_NAMES)}; nor "
        f"Playwright's own), and `playwright install chromium` failed ({reason}); " + INSTALL_HINT
    )
