"""The experimenter panel in a real browser, driving the real server process.

Keyboard, then an injected gamepad (the Gamepad API overridden in an init
script, as a USB joystick would appear), the alpha bar on the participant's
viser display (opened from the panel's display link, through the service), a
grasp, the end of the trial, and the export download; the display refused
without its link's token.
"""

from __future__ import annotations

import csv
import io
import re
import time
import zipfile

import pytest
from playwright.sync_api import Browser, Page, expect

from tests.e2e.conftest import Server

FAKE_PAD = """
window.__pad = {
  id: "Logitech Extreme 3D (Vendor: 046d Product: c215)", index: 0, connected: true,
  mapping: "", timestamp: 0, axes: [0, 0, 0, 0],
  buttons: Array.from({length: 12}, () => ({pressed: false, touched: false, value: 0})),
};
Navigator.prototype.getGamepads = function () { return [window.__pad, null, null, null]; };
"""


#: How long the participant display's page may take to show its first content.
DISPLAY_LOAD_MS = 120_000
#: How long the export of the module's trials may take to download.
EXPORT_MS = 120_000


def tcp(server: Server) -> list[float]:
    with server.api() as api:
        return api.get("/api/state").json()["p_tcp"]


def set_pad(page: Page, *, axes: list[float] | None = None, grasp: bool | None = None) -> None:
    if axes is not None:
        page.evaluate("(a) => { window.__pad.axes = a; window.__pad.timestamp += 1; }", axes)
    if grasp is not None:
        page.evaluate(
            "(g) => { window.__pad.buttons[0] = {pressed: g, touched: g, value: g ? 1 : 0}; }",
            grasp,
        )


def wait_for(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def test_a_whole_trial_from_the_panel(browser: Browser, server: Server, tmp_path):
    context = browser.new_context(accept_downloads=True, viewport={"width": 1100, "height": 700})
    context.add_init_script(FAKE_PAD)
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(server.base_url + "/")
    expect(page.get_by_test_id("state")).to_have_text("idle", timeout=20_000)
    expect(page.get_by_test_id("input-status")).to_contain_text("this page drives")

    # The participant's monitor is another window (its own context), so the panel stays a
    # visible, foreground page: a background tab gets no animation frames and sends no input.
    # It opens the panel's display link: the display comes through the service, with the
    # link's token, and the experimenter's view in the panel through the service too.
    link = page.get_by_test_id("participant-link").get_attribute("href", timeout=20_000)
    assert link and link.startswith(server.base_url + "/view/display/"), link
    assert "<svg" in page.get_by_test_id("display-qr").inner_html()
    assert "/view/experimenter/" in (page.get_by_test_id("view").get_attribute("src") or "")
    display_context = browser.new_context(viewport={"width": 640, "height": 480})
    participant = display_context.new_page()
    participant.goto(link)
    # A display page takes its scene's meshes in before its first drawing: measured 6 s on
    # an idle machine, 21-57 s with the cores busy (software WebGL, the loop, the panel).
    expect(participant.get_by_test_id("alpha-percent")).to_be_visible(timeout=DISPLAY_LOAD_MS)
    page.bring_to_front()
    assert page.evaluate("document.visibilityState") == "visible"

    page.get_by_test_id("task").select_option("tomato_paste")
    page.get_by_test_id("goal").select_option("default")
    page.get_by_test_id("mode-dial").check()
    page.get_by_test_id("start").click(no_wait_after=True)
    expect(page.get_by_test_id("state")).to_have_text("running", timeout=10_000)

    # Keyboard: the up arrow pushes the TCP forward (+x).
    page.locator("body").click(position={"x": 5, "y": 5})
    x0 = tcp(server)[0]
    page.keyboard.down("ArrowUp")
    time.sleep(1.0)
    page.keyboard.up("ArrowUp")
    assert tcp(server)[0] > x0 + 0.02, "the keyboard did not move the arm forward"

    # The gamepad appears after its first input event; its mapping screen shows it.
    page.evaluate("window.dispatchEvent(new Event('gamepadconnected'))")
    set_pad(page, axes=[0, 0, 0, 0])
    expect(page.get_by_test_id("pad-name")).to_contain_text("Extreme 3D")
    # Stick left (axis 0 negative) moves the TCP to the participant's left (+y).
    y0 = tcp(server)[1]
    set_pad(page, axes=[-1, 0, 0, 0])
    time.sleep(1.0)
    set_pad(page, axes=[0, 0, 0, 0])
    assert tcp(server)[1] > y0 + 0.02, "the joystick did not move the arm left"

    # The throttle is the dial: fully forward (-1, inverted) is alpha = 1.
    set_pad(page, axes=[0, 0, 0, -1])
    expect(page.get_by_test_id("live-alpha")).to_have_text("1.00", timeout=5_000)
    expect(participant.get_by_test_id("alpha-percent")).to_have_text("100 %", timeout=30_000)
    set_pad(page, axes=[0, 0, 0, 0.5])  # alpha = 0.25
    expect(participant.get_by_test_id("alpha-percent")).to_have_text("25 %", timeout=30_000)

    # Full assistance steers any push to the goal: push forward until the arm stops there.
    set_pad(page, axes=[0, -1, 0, -1])
    wait_for(
        lambda: "at goal" in page.get_by_test_id("live-safety").inner_text(),
        30.0,
        "the arm to reach the goal",
    )
    set_pad(page, axes=[0, 0, 0, -1], grasp=True)
    time.sleep(0.3)
    set_pad(page, grasp=False)
    expect(page.get_by_test_id("state")).to_have_text("idle", timeout=30_000)
    expect(page.get_by_test_id("trials").locator("tbody tr").first).to_contain_text(
        "yes", timeout=10_000
    )

    # The export writes every sample of the trial (a minute at 500 Hz is 30,000 rows, 26 MB
    # of CSV): 7 s of CPU, 23 s of wall clock with the cores busy.
    with page.expect_download(timeout=EXPORT_MS) as info:
        page.get_by_test_id("export").click()
    archive = tmp_path / "export.zip"
    info.value.save_as(archive)
    with zipfile.ZipFile(archive) as zf:
        trials = list(csv.DictReader(io.StringIO(zf.read("trials.csv").decode())))
        samples = list(csv.DictReader(io.StringIO(zf.read("samples.csv").decode())))
        events = list(csv.DictReader(io.StringIO(zf.read("events.csv").decode())))
        codebook = list(csv.DictReader(io.StringIO(zf.read("codebook.csv").decode())))
    trial = trials[-1]
    assert trial["task"] == "tomato_paste"
    assert trial["status"] == "ok"
    assert trial["grasp_success"].lower() in ("true", "1")
    mine = [s for s in samples if s["trial_id"] == trial["id"]]
    assert len(mine) == int(trial["samples_count"]) > 500
    assert [int(s["tick"]) for s in mine] == list(range(len(mine)))
    kinds = {e["kind"] for e in events if e["trial_id"] == trial["id"]}
    assert {"trial_start", "alpha_change", "button", "grasp_result", "trial_end"} <= kinds
    assert {row["file"] for row in codebook} >= {"trials.csv", "samples.csv", "events.csv"}
    assert not errors, errors
    display_context.close()
    context.close()


def open_panel(browser: Browser, server: Server, *, pad: bool) -> tuple[Page, list[str]]:
    """A panel page that drives, with the injected joystick or with the keyboard only."""
    context = browser.new_context(viewport={"width": 1100, "height": 700})
    if pad:
        context.add_init_script(FAKE_PAD)
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(server.base_url + "/")
    expect(page.get_by_test_id("state")).to_have_text("idle", timeout=20_000)
    expect(page.get_by_test_id("input-status")).to_contain_text("connected")
    page.get_by_test_id("take-over").click()  # another page may still hold the lease
    expect(page.get_by_test_id("input-status")).to_contain_text("this page drives")
    page.get_by_test_id("mode-dial").check()
    return page, errors


def test_every_dial_trial_starts_its_dial_at_half(browser: Browser, server: Server):
    """A keyboard dial left at 0.8 is at 0.5 in the next trial; a throttle must be put there."""
    page, errors = open_panel(browser, server, pad=False)
    # The keyboard's dial: ] six times in the first trial.
    page.get_by_test_id("start").click(no_wait_after=True)
    expect(page.get_by_test_id("state")).to_have_text("running", timeout=10_000)
    page.locator("body").click(position={"x": 5, "y": 5})
    for _ in range(6):
        page.keyboard.press("]")
    expect(page.get_by_test_id("live-alpha")).to_have_text("0.80", timeout=5_000)
    page.get_by_test_id("stop-abort").click()
    expect(page.get_by_test_id("state")).to_have_text("idle", timeout=10_000)
    expect(page.get_by_test_id("live-alpha")).to_have_text("0.80")

    # The next trial's dial starts at 0.5, and counts from there.
    page.get_by_test_id("start").click(no_wait_after=True)
    expect(page.get_by_test_id("state")).to_have_text("running", timeout=10_000)
    expect(page.get_by_test_id("live-alpha")).to_have_text("0.50", timeout=5_000)
    assert page.evaluate("window.soaDriver.alpha") == 0.5
    page.locator("body").click(position={"x": 5, "y": 5})
    page.keyboard.press("]")
    expect(page.get_by_test_id("live-alpha")).to_have_text("0.55", timeout=5_000)
    page.get_by_test_id("stop-abort").click()
    expect(page.get_by_test_id("state")).to_have_text("idle", timeout=10_000)
    with server.api() as api:
        trial = api.get("/api/trials?limit=1").json()[0]
    assert trial["alpha_initial"] == 0.5
    assert not errors, errors
    page.context.close()

    # A throttle left at 80 % (axis -0.6, inverted): the start is refused with what to do.
    page, errors = open_panel(browser, server, pad=True)
    page.evaluate("window.dispatchEvent(new Event('gamepadconnected'))")
    set_pad(page, axes=[0, 0, 0, -0.6])
    expect(page.get_by_test_id("pad-name")).to_contain_text("Extreme 3D")
    wait_for(lambda: page.evaluate("window.soaDriver.last.input.alpha") == 0.8, 5.0, "the throttle")
    page.get_by_test_id("start").click(no_wait_after=True)
    expect(page.get_by_test_id("message")).to_contain_text("set the dial to 50 %", timeout=5_000)
    expect(page.get_by_test_id("message")).to_contain_text("80 %")
    expect(page.get_by_test_id("state")).to_have_text("idle")
    set_pad(page, axes=[0, 0, 0, 0.02])  # 49 %: close enough
    page.get_by_test_id("start").click(no_wait_after=True)
    expect(page.get_by_test_id("state")).to_have_text("running", timeout=10_000)
    page.get_by_test_id("stop-abort").click()
    expect(page.get_by_test_id("state")).to_have_text("idle", timeout=10_000)
    assert not errors, errors
    page.context.close()


#: One stick as `GET /api/server-devices` lists it with `--input server` (that endpoint's
#: own test, with the service's reader thread behind it: tests/api/test_server_input.py).
SERVER_STICK = {
    "role": "stick",
    "key": "Logitech Extreme 3D (Vendor: 046d Product: c215)",
    "path": "/dev/input/event7",
    "mapping": {
        "gamepad_id": "default",
        "os": "linux-evdev",
        "x_axis": 0,
        "y_axis": 1,
        "twist_axis": 5,
        "dial_axis": 6,
        "grasp_button": 0,
        "invert_x": False,
        "invert_y": True,
        "invert_twist": False,
        "invert_dial": True,
        "dial_kind": "absolute",
    },
    "axes": [
        {"code": c, "name": n, "value": v, "min": 0, "max": m, "flat": 0}
        for c, n, v, m in [
            (0, "ABS_X", 512, 1023),
            (1, "ABS_Y", 0, 1023),
            (5, "ABS_RZ", 128, 255),
            (6, "ABS_THROTTLE", 255, 255),
        ]
    ],
    "buttons": [
        {"index": 0, "name": "BTN_TRIGGER", "pressed": True},
        {"index": 1, "name": "BTN_THUMB", "pressed": False},
    ],
}


def test_the_panel_maps_a_server_stick_and_hides_it_for_a_page(browser: Browser, server: Server):
    # Mapping needs no lease: these pages may watch while another drives.
    errors: list[str] = []
    context = browser.new_context(viewport={"width": 1100, "height": 700})
    page = context.new_page()
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(server.base_url + "/")
    expect(page.get_by_test_id("input-status")).to_contain_text("connected", timeout=20_000)
    page.wait_for_timeout(1500)  # the first poll was answered: this service reads a page
    expect(page.get_by_test_id("server-devices")).to_be_hidden()
    context.close()

    context = browser.new_context(viewport={"width": 1100, "height": 700})
    page = context.new_page()
    page.route("**/api/server-devices", lambda route: route.fulfill(json=[SERVER_STICK]))
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(server.base_url + "/")
    expect(page.get_by_test_id("server-devices")).to_be_visible(timeout=20_000)
    expect(page.get_by_test_id("sd-name")).to_contain_text("stick: Logitech Extreme 3D")
    expect(page.get_by_test_id("sd-raw")).to_contain_text("ABS_Y 0")
    expect(page.get_by_test_id("sd-raw")).to_contain_text("held: BTN_TRIGGER")
    expect(page.get_by_test_id("sd-twist_axis")).to_have_value("5")
    page.get_by_test_id("sd-twist_axis").select_option("0")  # say the twist were ABS_X
    page.get_by_test_id("sd-save").click()
    expect(page.get_by_test_id("message")).to_contain_text("server mapping saved")
    with server.api() as api:
        saved = api.get("/api/gamepad-mappings").json()
    (mine,) = [m for m in saved if m["os"] == "linux-evdev"]
    assert mine["gamepad_id"] == SERVER_STICK["key"]
    assert (mine["twist_axis"], mine["y_axis"], mine["invert_y"]) == (0, 1, True)
    assert not errors, errors
    context.close()


def count_trial_starts(page: Page) -> list[str]:
    """The panel's ``POST /api/trials`` requests from now on (each is a start)."""
    starts: list[str] = []
    page.on(
        "request",
        lambda r: (
            starts.append(r.url) if r.method == "POST" and r.url.endswith("/api/trials") else None
        ),
    )
    return starts


def start_by_click_and_grasp_with_space(page: Page) -> None:
    """Click *Start trial*, then press the grasp key with nothing else in between."""
    page.get_by_test_id("start").click(no_wait_after=True)
    expect(page.get_by_test_id("state")).to_have_text("running", timeout=10_000)
    page.keyboard.down(" ")
    page.wait_for_timeout(300)
    page.keyboard.up(" ")


def test_space_after_clicking_start_grasps_and_does_not_press_start_again(
    browser: Browser, server: Server
):
    page, errors = open_panel(browser, server, pad=False)
    starts = count_trial_starts(page)
    start_by_click_and_grasp_with_space(page)
    # The button gave the keyboard back: space went to the arm, a grasp ran and ended the trial.
    assert page.evaluate("document.activeElement === document.body")
    expect(page.get_by_test_id("live-grasp")).to_have_text(
        re.compile(r"^(approach|close|lift|succeeded|failed)"), timeout=10_000
    )
    expect(page.get_by_test_id("state")).to_have_text("idle", timeout=60_000)
    page.wait_for_timeout(500)
    assert len(starts) == 1, starts
    with server.api() as api:
        trial = api.get("/api/trials?limit=1").json()[0]
    assert trial["grasp_success"] is not None  # the grasp action ran to its verdict
    assert not errors, errors
    page.context.close()


def test_after_a_trial_the_status_line_and_the_grasp_box_say_how_it_ended(
    browser: Browser, server: Server
):
    page, errors = open_panel(browser, server, pad=False)
    page.locator("body").click(position={"x": 5, "y": 5})
    # While it runs: the status line says it started; the grasp box the distance to the goal.
    page.get_by_test_id("start").click(no_wait_after=True)
    expect(page.get_by_test_id("message")).to_contain_text("started", timeout=10_000)
    trial_id = page.get_by_test_id("message").inner_text().split()[1]
    expect(page.get_by_test_id("live-grasp")).to_contain_text("cm to goal", timeout=10_000)
    page.keyboard.down(" ")
    page.wait_for_timeout(300)
    page.keyboard.up(" ")
    expect(page.get_by_test_id("state")).to_have_text("idle", timeout=60_000)
    # Ended: the line follows the trial, the box gives the grasp's verdict, not a distance.
    message = page.get_by_test_id("message")
    expect(message).to_have_text(
        re.compile(rf"trial {trial_id} ended: ok · grasp (succeeded|failed)"), timeout=10_000
    )
    grasp = page.get_by_test_id("live-grasp")
    expect(grasp).to_have_text(re.compile(r"^(succeeded|failed) · object"))
    assert "cm to goal" not in grasp.inner_text()
    assert not errors, errors
    page.context.close()


def test_keys_still_drive_the_arm_after_a_click_into_the_3d_view(browser: Browser, server: Server):
    page, errors = open_panel(browser, server, pad=False)
    page.locator("body").click(position={"x": 5, "y": 5})
    page.get_by_test_id("start").click(no_wait_after=True)
    expect(page.get_by_test_id("state")).to_have_text("running", timeout=10_000)
    page.get_by_test_id("view").click()  # as the experimenter clicks to turn the view
    page.wait_for_function("document.activeElement.tagName !== 'IFRAME'", timeout=5_000)
    x0 = tcp(server)[0]
    page.keyboard.down("ArrowUp")
    time.sleep(1.0)
    page.keyboard.up("ArrowUp")
    assert tcp(server)[0] > x0 + 0.02, "the keys went into the 3D view, not to the arm"
    page.get_by_test_id("stop-abort").click()
    expect(page.get_by_test_id("state")).to_have_text("idle", timeout=10_000)
    assert not errors, errors
    page.context.close()


def test_the_mapping_screen_names_the_axes_as_the_robot_frame_does(
    browser: Browser, server: Server
):
    page, errors = open_panel(browser, server, pad=True)
    page.evaluate("window.dispatchEvent(new Event('gamepadconnected'))")
    set_pad(page, axes=[0, 0, 0, 0])
    expect(page.get_by_test_id("pad-name")).to_contain_text("Extreme 3D")
    # Base frame: x forward (away from the participant), y left, z up; as README and TCP say.
    expect(page.get_by_test_id("map-forward")).to_contain_text("forward/back (x)")
    expect(page.get_by_test_id("map-left")).to_contain_text("left/right (y)")
    expect(page.get_by_test_id("map-up")).to_contain_text("up/down (z")
    table = page.locator("table.mapping").first.inner_text()
    assert "x (left/right)" not in table and "y (forward/back)" not in table
    # Live values in the same frame: stick left is +y, stick forward (axis 1 at -1) is +x.
    set_pad(page, axes=[-1, 0, 0, 0])
    expect(page.get_by_test_id("live-left")).to_have_text("1.00", timeout=5_000)
    expect(page.get_by_test_id("live-forward")).to_have_text("0.00")
    set_pad(page, axes=[0, -1, 0, 0])
    expect(page.get_by_test_id("live-forward")).to_have_text("1.00", timeout=5_000)
    hint = page.get_by_test_id("keyboard-hint").inner_text()
    assert "forward/back (x)" in hint and "left/right (y)" in hint
    assert not errors, errors
    page.context.close()


#: How far the recent trials' table and the page stick out of their boxes (px).
OVERFLOW = """() => {
  const table = document.querySelector('[data-testid=trials]');
  const box = table.closest('fieldset');
  const t = table.getBoundingClientRect(), b = box.getBoundingClientRect();
  return {
    table_past_box: t.right - b.right,
    box_scroll: box.scrollWidth - box.clientWidth,
    page_scroll: document.documentElement.scrollWidth - document.documentElement.clientWidth,
    rows: table.querySelectorAll('tbody tr').length,
  };
}"""


@pytest.mark.parametrize("width", [1280, 1024])
def test_recent_trials_fit_their_column(browser: Browser, server: Server, width: int):
    with server.api() as api:  # a row with the longest names
        api.post("/api/trials/current/stop", json={"status": "aborted"})
        started = api.post("/api/trials", json={"task": "tomato_paste", "goal": "default"})
        assert started.status_code == 201, started.text
        assert api.post("/api/trials/current/stop", json={"status": "aborted"}).status_code == 200
    context = browser.new_context(viewport={"width": width, "height": 800})
    page = context.new_page()
    page.goto(server.base_url + "/")
    expect(page.get_by_test_id("trials").locator("tbody tr").first).to_contain_text(
        "tomato_paste", timeout=20_000
    )
    sizes = page.evaluate(OVERFLOW)
    assert sizes["rows"] >= 1
    assert sizes["table_past_box"] <= 0.5, sizes
    assert sizes["box_scroll"] <= 0, sizes
    assert sizes["page_scroll"] <= 0, sizes
    context.close()


def test_loading_the_panel_finds_everything_it_asks_for(browser: Browser, server: Server):
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    page = context.new_page()
    missing: list[str] = []
    page.on(
        "response", lambda r: missing.append(f"{r.status} {r.url}") if r.status == 404 else None
    )
    page.goto(server.base_url + "/")
    expect(page.get_by_test_id("state")).to_have_text(re.compile("idle|running"), timeout=20_000)
    page.wait_for_timeout(1500)
    # The page names its icon, and the static route serves it (no /favicon.ico guess).
    icon = page.evaluate(
        "document.querySelector('link[rel=icon]') && document.querySelector('link[rel=icon]').href"
    )
    assert icon, "the panel names no icon: the browser asks for /favicon.ico and gets a 404"
    with server.api() as api:
        res = api.get(icon)
    assert res.status_code == 200 and res.headers["content-type"].startswith("image/svg+xml")
    # A page that names none (the analysis report) gets the same icon where browsers look.
    with server.api() as api:
        guess = api.get("/favicon.ico")
    assert guess.status_code == 200 and guess.content == res.content
    assert missing == [], missing
    context.close()


def test_the_display_is_refused_without_its_links_token(browser: Browser, server: Server):
    context = browser.new_context(viewport={"width": 640, "height": 480})
    page = context.new_page()
    for address in ("/view/display/not-the-token/", "/view/display/"):
        response = page.goto(server.base_url + address)
        assert response is not None and response.status == 404, address
        expect(page.get_by_test_id("alpha-percent")).to_have_count(0)
    # The view's WebSocket with a made-up token is closed before any scene is sent.
    closed = page.evaluate(
        """(url) => new Promise((resolve) => {
            const ws = new WebSocket(url, ["viser-v" + "0"]);
            let got = 0;
            ws.onmessage = () => { got += 1; };
            ws.onclose = (ev) => resolve({code: ev.code, got});
            setTimeout(() => resolve({code: -1, got}), 10000);
        })""",
        server.base_url.replace("http://", "ws://") + "/view/display/not-the-token",
    )
    assert closed["got"] == 0 and closed["code"] != -1, closed
    context.close()
