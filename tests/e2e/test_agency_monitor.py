"""The panel's agency monitor in a real browser: θd and α plotted live, nothing in a blind trial."""

from __future__ import annotations

import os
import re
import time
from collections.abc import Iterator

import pytest
from playwright.sync_api import Browser, Page, expect

from tests.e2e.conftest import Server, start_server
from tests.e2e.test_tablet import act, new_session, skip_to

KEYS = ("monitor-theta", "monitor-alpha")


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """The e2e server, given longer to come up on a loaded two-core machine."""
    root = tmp_path_factory.mktemp("e2e-monitor")
    srv = start_server(root / "data", root / "server.log", timeout_s=300.0)
    yield srv
    code = srv.stop()
    assert code == 0, f"server exited with {code} on SIGTERM:\n{srv.log()}"


def plotted(page: Page, testid: str) -> int:
    """How many points the monitor's ``testid`` line has."""
    return int(page.get_by_test_id(testid).get_attribute("data-n") or 0)


def wait_for(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def test_the_monitor_plots_a_trial_live_and_nothing_of_a_blind_one(
    browser: Browser, server: Server
):
    page = browser.new_page(viewport={"width": 1100, "height": 900})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    # The experimenter's 3D view is not under test: its WebGL would only take the CPU.
    page.route(re.compile(rf"//[^/]+:{server.viser_experimenter_port}/"), lambda r: r.abort())
    page.goto(server.base_url + "/", timeout=120_000)
    expect(page.get_by_test_id("state")).to_have_text("idle", timeout=20_000)
    expect(page.get_by_test_id("input-status")).to_contain_text("this page drives")

    # A trial with alpha shown, driven forward from the keyboard: both lines grow.
    with server.api() as api:
        trial = {"task": "cylinder", "goal": "far", "alpha_mode": "fixed", "alpha": 0.6}
        assert api.post("/api/trials", json=trial).status_code == 201
    expect(page.get_by_test_id("state")).to_have_text("running", timeout=30_000)
    page.locator("body").click(position={"x": 5, "y": 5}, timeout=120_000)
    page.keyboard.down("ArrowLeft")  # across the straight line to the goal: theta_d > 0
    try:
        wait_for(lambda: plotted(page, "monitor-theta") > 5, 15, "theta_d plotted")
        first = {k: plotted(page, k) for k in KEYS}
        assert first["monitor-alpha"] > 5
        time.sleep(1.5)
        later = {k: plotted(page, k) for k in KEYS}
        assert all(later[k] > first[k] for k in KEYS), (first, later)  # it updates
        expect(page.get_by_test_id("monitor-proxy")).not_to_have_text("–")
        assert page.get_by_test_id("monitor-blind").is_hidden()
        if os.environ.get("SOALAB_SCREENSHOT_DIR"):
            page.get_by_test_id("agency-monitor").screenshot(
                path=os.path.join(os.environ["SOALAB_SCREENSHOT_DIR"], "agency-monitor.png")
            )
    finally:
        page.keyboard.up("ArrowLeft")
    with server.api() as api:
        assert api.post("/api/trials/current/stop", json={"status": "ok"}).status_code == 200
    expect(page.get_by_test_id("state")).to_have_text("idle", timeout=30_000)

    # A perception-test trial (blind): nothing alpha or theta_d could be read from is drawn.
    with server.api() as api:
        sid = new_session(api)
        skip_to(api, sid, "perception/round-1/trial-1")
        act(api, sid, "start_trial")
    expect(page.get_by_test_id("state")).to_have_text("running", timeout=30_000)
    page.locator("body").click(position={"x": 5, "y": 5}, timeout=120_000)
    page.keyboard.down("ArrowLeft")
    try:
        expect(page.get_by_test_id("monitor-blind")).to_be_visible(timeout=30_000)
        for _ in range(10):
            assert page.evaluate("window.soaMonitor.points()") == 0
            assert {k: plotted(page, k) for k in KEYS} == {k: 0 for k in KEYS}
            assert page.get_by_test_id("monitor-proxy").inner_text() == "–"
            time.sleep(0.2)
    finally:
        page.keyboard.up("ArrowLeft")
    with server.api() as api:
        act(api, sid, "stop_trial")
    assert errors == []
