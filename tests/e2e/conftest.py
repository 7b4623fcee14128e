"""A real server process and a real headless Chromium.

The Chromium is one on PATH or Playwright's own, else ``playwright install chromium`` is
run; if that fails too the run stops with one message saying how to install one
(``backend.chromium``). Browser tests never skip.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from playwright.sync_api import Browser, Playwright, sync_playwright

from backend.bench_server import CHROMIUM_ARGS, ServerProcess, start_server
from backend.chromium import ChromiumMissingError, ensure_chromium

Server = ServerProcess

__all__ = ["CHROMIUM_ARGS", "Server", "start_server"]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    root = tmp_path_factory.mktemp("e2e")
    srv = start_server(root / "data", root / "server.log")
    yield srv
    code = srv.stop()
    assert code == 0, f"server exited with {code} on SIGTERM:\n{srv.log()}"


@pytest.fixture(scope="module")
def playwright() -> Iterator[Playwright]:
    with sync_playwright() as p:
        yield p


@pytest.fixture(scope="session")
def chromium_executable() -> str:
    """A Chromium's path; without one the whole run stops with one message (never a skip)."""
    try:
        return ensure_chromium()
    except ChromiumMissingError as exc:
        pytest.exit(str(exc), returncode=pytest.ExitCode.TESTS_FAILED)


@pytest.fixture(scope="module")
def browser(playwright: Playwright, chromium_executable: str) -> Iterator[Browser]:
    b = playwright.chromium.launch(executable_path=chromium_executable, args=CHROMIUM_ARGS)
    yield b
    b.close()


@pytest.fixture(autouse=True)
def _close_pages_after_each_test(request: pytest.FixtureRequest) -> Iterator[None]:
    """Close every page a browser test opened, passed or failed.

    A page left open (a 3D view drawn in software, a display) keeps taking a core for the
    rest of the module's tests: one failure would slow, and then fail, the tests after it.
    """
    yield
    if "browser" in request.fixturenames:
        browser: Browser = request.getfixturevalue("browser")
        for context in list(browser.contexts):
            context.close()
