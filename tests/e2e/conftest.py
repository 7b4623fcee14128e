"""A real server process and a real headless Chromium (Debian's, found on PATH)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from playwright.sync_api import Browser, Playwright, sync_playwright

from backend.bench_server import CHROMIUM_ARGS, ServerProcess, chromium_path, start_server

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


@pytest.fixture(scope="module")
def browser(playwright: Playwright) -> Iterator[Browser]:
    path = chromium_path()
    if path is None:  # a failure, never a skip
        pytest.fail("Chromium is not installed: apt-get install -y chromium (see .ci/run)")
    b = playwright.chromium.launch(executable_path=path, args=CHROMIUM_ARGS)
    yield b
    b.close()
