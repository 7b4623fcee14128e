"""The participant's monitor in a real browser: readable from the seat, nothing else shown.

The display is opened as on the monitor across the table (1280 x 720 and a small
640 x 480 window); the alpha it shows is set by the service (fixed-alpha trials
started through the API). With ``SOALAB_SCREENSHOT_DIR`` set, the monitor is
photographed (the README's picture).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Browser, Page, expect

from tests.e2e.conftest import Server, start_server

SHOTS = os.environ.get("SOALAB_SCREENSHOT_DIR")

#: What the monitor shows, measured in one call (the page's main thread is busy drawing
#: the scene in software WebGL, so each round trip can wait seconds on a loaded machine):
#: the percentage's type, the boxes, the fill's fraction of the bar, the WCAG contrast
#: ratio of the percentage on its background, and every element a person can see that is
#: neither the 3D canvas nor the monitor's own (viser's interface, if any shows).
MEASURE = """() => {
  const q = (s) => document.querySelector(s);
  const box = (el) => { const r = el.getBoundingClientRect();
    return {x: r.x, y: r.y, width: r.width, height: r.height}; };
  const rgb = (s) => s.match(/[0-9.]+/g).slice(0, 3).map(Number);
  const lum = ([r, g, b]) => {
    const f = (c) => { c /= 255; return c <= 0.03928 ? c / 12.92 : ((c + 0.055) / 1.055) ** 2.4; };
    return 0.2126 * f(r) + 0.7152 * f(g) + 0.0722 * f(b);
  };
  const percent = q('[data-testid=alpha-percent]');
  const monitor = q('[data-testid=alpha-monitor]');
  const text = lum(rgb(getComputedStyle(percent).color));
  const back = lum(rgb(getComputedStyle(monitor).backgroundColor));
  const bar = q('[data-testid=alpha-bar]');
  const inner = bar.clientWidth;  // inside its border
  const ours = (el) => el.closest('.soalab-monitor, .soalab-fullscreen');
  const foreign = [];
  for (const el of document.body.querySelectorAll('*')) {
    if (el.tagName === 'CANVAS' || el.tagName === 'STYLE' || ours(el)) continue;
    const cs = getComputedStyle(el);
    if (cs.visibility !== 'visible' || cs.display === 'none' || Number(cs.opacity) === 0) continue;
    const r = el.getBoundingClientRect();
    if (r.width < 1 || r.height < 1) continue;
    if (r.right <= 0 || r.bottom <= 0 || r.left >= innerWidth || r.top >= innerHeight) continue;
    foreign.push(el.tagName + '.' + el.className + ' ' + (el.textContent || '').slice(0, 40));
  }
  return {
    text: percent.textContent,
    font_px: parseFloat(getComputedStyle(percent).fontSize),
    percent: box(percent), bar: box(bar), monitor: box(monitor),
    canvas: box(q('canvas')),
    fill: q('[data-testid=alpha-fill]').getBoundingClientRect().width / inner,
    contrast: (Math.max(text, back) + 0.05) / (Math.min(text, back) + 0.05),
    foreign,
  };
}"""

#: Generous: a page drawing viser in software on a loaded machine answers slowly.
PAGE_TIMEOUT_MS = 120_000


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """The service, given longer to come up: its view process draws two scenes first."""
    root = tmp_path_factory.mktemp("monitor")
    srv = start_server(root / "data", root / "server.log", timeout_s=300.0)
    yield srv
    code = srv.stop()
    assert code == 0, f"server exited with {code} on SIGTERM:\n{srv.log()}"


def set_alpha(server: Server, alpha: float) -> None:
    """Stop any trial and start a fixed-alpha one: the service shows ``alpha`` from then on."""
    with server.api() as api:
        api.post("/api/trials/current/stop", json={"status": "aborted"})
        res = api.post(
            "/api/trials",
            json={"task": "cylinder", "goal": "far", "alpha_mode": "fixed", "alpha": alpha},
        )
        assert res.status_code == 201, res.text


def open_monitor(browser: Browser, server: Server, width: int, height: int) -> Page:
    context = browser.new_context(viewport={"width": width, "height": height})
    context.set_default_timeout(PAGE_TIMEOUT_MS)
    page = context.new_page()
    page.goto(f"http://127.0.0.1:{server.viser_port}/")
    expect(page.get_by_test_id("alpha-percent")).to_be_visible(timeout=PAGE_TIMEOUT_MS)
    return page


def shows(page: Page, text: str) -> dict:
    """Wait until the percentage reads ``text``; then everything :data:`MEASURE` measures."""
    expect(page.get_by_test_id("alpha-percent")).to_have_text(text, timeout=PAGE_TIMEOUT_MS)
    return page.evaluate(MEASURE)


@pytest.mark.parametrize(("width", "height"), [(1280, 720), (640, 480)])
def test_the_monitor_shows_a_bar_across_and_a_large_percentage_that_follow_alpha(
    browser: Browser, server: Server, width: int, height: int
) -> None:
    set_alpha(server, 0.3)
    page = open_monitor(browser, server, width, height)
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    m = shows(page, "30 %")

    # Large, high-contrast type; a bar across most of the display's width, at its foot.
    assert m["font_px"] >= 48 and m["percent"]["height"] >= 48
    assert m["contrast"] >= 7.0  # WCAG AAA for text of any size
    assert m["bar"]["width"] >= 0.5 * width
    assert m["monitor"]["width"] == pytest.approx(width, abs=1)
    assert m["monitor"]["y"] + m["monitor"]["height"] == pytest.approx(height, abs=1)
    assert m["fill"] == pytest.approx(0.30, abs=0.01)
    # Nothing of viser's interface shows; the 3D scene fills the display behind the bar.
    assert m["foreign"] == []
    assert m["canvas"]["width"] >= width - 1 and m["canvas"]["height"] >= height - 1

    # The bar and the number follow alpha.
    set_alpha(server, 0.85)
    assert shows(page, "85 %")["fill"] == pytest.approx(0.85, abs=0.01)
    set_alpha(server, 0.0)
    assert shows(page, "0 %")["fill"] == pytest.approx(0.0, abs=0.01)
    with server.api() as api:
        api.post("/api/trials/current/stop", json={"status": "aborted"})
    assert not errors, errors
    page.context.close()


def test_the_full_screen_button_puts_the_monitor_full_screen_and_hides_itself(
    browser: Browser, server: Server
) -> None:
    set_alpha(server, 0.6)
    page = open_monitor(browser, server, 1280, 720)
    shows(page, "60 %")
    if SHOTS:
        page.wait_for_timeout(3000)  # software WebGL draws the scene in about a second
        Path(SHOTS).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(SHOTS) / "participant-display.png"))
    # On top of everything, where a click lands on it.
    on_top = page.evaluate(
        """() => { const b = document.querySelector('[data-testid=fullscreen]');
        const r = b.getBoundingClientRect();
        return document.elementFromPoint(r.x + r.width / 2, r.y + r.height / 2) === b; }"""
    )
    assert on_top
    # The button's own click handler (run with the user activation the browser asks for:
    # a pointer click on this machine's software-drawn page waits minutes for its turn).
    page.evaluate("document.querySelector('[data-testid=fullscreen]').click()")
    page.wait_for_function("document.fullscreenElement === document.documentElement")
    hidden = page.evaluate(
        "getComputedStyle(document.querySelector('[data-testid=fullscreen]')).display"
    )
    assert hidden == "none"
    m = page.evaluate(MEASURE)
    assert m["text"] == "60 %" and m["foreign"] == [] and m["font_px"] >= 48
    page.evaluate("document.exitFullscreen()")
    with server.api() as api:
        api.post("/api/trials/current/stop", json={"status": "aborted"})
    page.context.close()
