"""Replay from the panel, in a real browser: a recorded trial's Replay opens its replay page.

The panel's "Recent trials" has a Replay button per ended trial; it opens the
replay (``soalab replay``, run by the service, relayed at ``/view/replay/``) in
a new tab, with its controls (play/pause, the time slider, the speed) and its
plot of theta_d and alpha; scrubbing moves the shown time. Two checked trials
replay side by side. With ``SOALAB_SCREENSHOT_DIR`` set, the panel's "Recent trials"
is saved there as ``panel-replay.png`` (the README's picture).
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Browser, Page, expect

from tests.e2e.conftest import Server, start_server

#: The replay loads its trials and builds the twin's scene in a child process: on a loaded
#: two-core machine with software WebGL, its page takes a while to come up.
REPLAY_UP_MS = 240_000
#: The replay page's software WebGL can hold the tab's main thread for seconds at a time.
PAGE_BUSY_MS = 120_000
#: Seconds of samples the replayed trial has at least: played at a tenth of real time, it
#: lasts ten times that, which must outlast the busy tab's delay between Play and Pause (the
#: check that Pause held the time needs the replay paused before its end). With 1 s, a
#: loaded run's Pause once arrived after the replay had reached its end.
REPLAYED_TRIAL_MIN_S = 6
SHOTS = os.environ.get("SOALAB_SCREENSHOT_DIR")
_SHOWN_T = re.compile(r"t = (\d+\.\d{3}) s · tick")


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """The e2e server, given longer to come up on a loaded two-core machine."""
    root = tmp_path_factory.mktemp("e2e-replay")
    srv = start_server(root / "data", root / "server.log", timeout_s=300.0)
    yield srv
    code = srv.stop()
    assert code == 0, f"server exited with {code} on SIGTERM:\n{srv.log()}"


def record_trial(page: Page, server: Server, goal: str, min_s: int = 1) -> int:
    """Run a fixed-alpha trial of at least ``min_s`` (1-9) seconds through the API; its id
    once the panel lists it ended."""
    assert 1 <= min_s <= 9, min_s
    with server.api() as api:
        res = api.post(
            "/api/trials",
            json={"task": "cylinder", "goal": goal, "alpha_mode": "fixed", "alpha": 0.6},
        )
        assert res.status_code == 201, res.text
        trial_id = int(res.json()["id"])
    expect(page.get_by_test_id("state")).to_have_text("running", timeout=30_000)
    # At least min_s seconds of samples: the live line ends with the elapsed time.
    expect(page.get_by_test_id("live-trial")).to_have_text(
        re.compile(rf" ([{min_s}-9]|[1-9]\d+)\.\d s$"), timeout=PAGE_BUSY_MS
    )
    with server.api() as api:
        assert api.post("/api/trials/current/stop", json={"status": "ok"}).status_code == 200
    expect(page.get_by_test_id("state")).to_have_text("idle", timeout=30_000)
    expect(page.get_by_test_id(f"replay-{trial_id}")).to_be_visible(timeout=30_000)
    return trial_id


def shown_time(replay: Page, pane: int = 0) -> float:
    """The replay time a pane says it shows (s), from its state line."""
    text = replay.get_by_text(_SHOWN_T).nth(pane).inner_text()
    m = _SHOWN_T.search(text)
    assert m, text
    return float(m.group(1))


def test_replay_from_the_panel_shows_its_controls_and_plot_and_scrubs(
    browser: Browser, server: Server
):
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    # The live experimenter's view is not under test: its WebGL would only take the CPU.
    page.route(re.compile(r"/view/experimenter/"), lambda r: r.abort())
    page.goto(server.base_url + "/", timeout=120_000)
    expect(page.get_by_test_id("state")).to_have_text("idle", timeout=30_000)

    first = record_trial(page, server, "far")
    second = record_trial(page, server, "near", min_s=REPLAYED_TRIAL_MIN_S)

    # Replay one trial: a new tab with the replay page.
    with page.expect_popup(timeout=REPLAY_UP_MS) as popup:
        page.get_by_test_id(f"replay-{second}").click()
    replay = popup.value
    replay.set_default_timeout(PAGE_BUSY_MS)
    replay.set_viewport_size({"width": 900, "height": 700})  # less canvas to draw in software
    expect(page.get_by_test_id("message")).to_contain_text(
        f"replay of trial {second}", timeout=REPLAY_UP_MS
    )
    expect(replay.get_by_role("button", name="Play")).to_be_visible(timeout=REPLAY_UP_MS)
    expect(replay.get_by_text(f"Trial {second} (left)")).to_be_visible(timeout=PAGE_BUSY_MS)
    expect(replay.get_by_text("time (s)")).to_be_visible(timeout=PAGE_BUSY_MS)
    expect(replay.get_by_text("speed", exact=True)).to_be_visible(timeout=PAGE_BUSY_MS)
    expect(replay.locator(".uplot")).to_have_count(1, timeout=PAGE_BUSY_MS)
    expect(replay.get_by_text(f"trial {second}: θd and α")).to_be_visible(timeout=PAGE_BUSY_MS)
    assert shown_time(replay) == 0.0

    # Scrub: the slider to the end shows the trial's last sample's time.
    slider = replay.get_by_role("slider")
    end = float(slider.get_attribute("aria-valuemax") or 0)
    assert end >= 1.0
    slider.focus()
    replay.keyboard.press("End")
    expect(replay.get_by_text(_SHOWN_T)).not_to_have_text(
        re.compile(r"t = 0\.000 s"), timeout=PAGE_BUSY_MS
    )
    assert shown_time(replay) == pytest.approx(end, abs=0.01)
    replay.keyboard.press("Home")
    expect(replay.get_by_text(_SHOWN_T)).to_contain_text("t = 0.000 s", timeout=PAGE_BUSY_MS)

    # The speed, then play and pause: the shown time moves on, and then holds.
    # (The page never navigates: a click need not wait for the busy tab to say so.)
    speed = replay.get_by_role("combobox", name="speed")
    speed.click(no_wait_after=True)
    replay.get_by_role("option", name="0.1x").click(no_wait_after=True)
    expect(speed).to_have_value("0.1x", timeout=PAGE_BUSY_MS)
    toggle = replay.get_by_role("button", name=re.compile(r"^(Play|Pause)$"))
    toggle.click(no_wait_after=True)
    expect(replay.get_by_text(_SHOWN_T)).not_to_have_text(
        re.compile(r"t = 0\.000 s"), timeout=PAGE_BUSY_MS
    )
    toggle.click(no_wait_after=True)
    expect(toggle).to_have_text("Play", timeout=PAGE_BUSY_MS)
    paused_at = shown_time(replay)
    assert 0.0 < paused_at < end  # at a tenth of real time, well before the end
    replay.wait_for_timeout(1500)
    assert shown_time(replay) == paused_at
    replay.close()

    # Two checked trials side by side: a pane each, on one time line.
    pair = page.get_by_test_id("replay-pair")
    expect(pair).to_be_disabled()
    page.get_by_test_id(f"pick-{first}").check()
    page.get_by_test_id(f"pick-{second}").check()
    expect(pair).to_be_enabled()
    if SHOTS:  # the README's picture of the panel's replay actions
        Path(SHOTS).mkdir(parents=True, exist_ok=True)
        page.get_by_test_id("recent-trials").screenshot(path=str(Path(SHOTS) / "panel-replay.png"))
    with page.expect_popup(timeout=REPLAY_UP_MS) as popup:
        pair.click()
    replay = popup.value
    replay.set_default_timeout(PAGE_BUSY_MS)
    replay.set_viewport_size({"width": 900, "height": 700})
    expect(replay.get_by_text(f"Trial {first} (left)")).to_be_visible(timeout=REPLAY_UP_MS)
    expect(replay.get_by_text(f"Trial {second} (right)")).to_be_visible(timeout=PAGE_BUSY_MS)
    expect(replay.locator(".uplot")).to_have_count(2, timeout=PAGE_BUSY_MS)
    replay.close()
    assert errors == []
