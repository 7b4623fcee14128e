"""The participant's tablet in a real browser, against the real server process.

The server is served on the network (``0.0.0.0``) with an experimenter secret,
as a lab runs it for a tablet: the experimenter's API calls carry the secret,
the tablet only its session's token. Sessions are moved on through the API
(the panel's actions); the tablet page is polled by Chromium as on a real
tablet: pairing, answering, reloading mid-survey, double submission, a foreign
token, and the layout in both orientations.
"""

from __future__ import annotations

import itertools
import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import segno
from playwright.sync_api import Browser, BrowserContext, Page, expect

from tests.e2e.conftest import Server, start_server

SECRET = "e2e-tablet-experimenter-secret"
SEED = 1
DEMOGRAPHICS_STEP = "demographics/survey"
ROUND_1_SURVEY = "perception/round-1/survey"
#: How long the tablet may take to show a change (it polls every second).
POLL_MS = 5_000

_codes = itertools.count(1)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """The service on a non-loopback address: the panel's API needs the secret."""
    root = tmp_path_factory.mktemp("e2e-tablet")
    srv = start_server(
        root / "data",
        root / "server.log",
        env={"SOALAB_HOST": "0.0.0.0", "SOALAB_EXPERIMENTER_SECRET": SECRET},
    )
    yield srv
    code = srv.stop()
    assert code == 0, f"server exited with {code} on SIGTERM:\n{srv.log()}"


@pytest.fixture(scope="module")
def api(server: Server) -> Iterator[httpx.Client]:
    """The experimenter's API client (with the secret)."""
    with httpx.Client(
        base_url=server.base_url, timeout=10.0, headers={"Authorization": f"Bearer {SECRET}"}
    ) as client:
        yield client


# -- helpers ------------------------------------------------------------------------------


def ok(res: httpx.Response, status: int = 200) -> Any:
    assert res.status_code == status, f"{res.request.method} {res.request.url}: {res.text}"
    return res.json()


def new_session(api: httpx.Client) -> int:
    """A new participant (seed 1) and their session, at its first step."""
    code = f"TAB{next(_codes):02d}"
    participant = ok(api.post("/api/participants", json={"code": code, "seed": SEED}), 201)
    session = ok(api.post("/api/sessions", json={"participant_id": participant["id"]}), 201)
    assert session["step"]["id"] == "demographics/welcome"
    return int(session["id"])


def view(api: httpx.Client, sid: int) -> dict[str, Any]:
    return ok(api.get(f"/api/sessions/{sid}"))


def act(api: httpx.Client, sid: int, action: str, **extra: Any) -> dict[str, Any]:
    body = {"action": action, "revision": view(api, sid)["revision"], **extra}
    return ok(api.post(f"/api/sessions/{sid}/actions", json=body))


def skip_to(api: httpx.Client, sid: int, step_id: str) -> dict[str, Any]:
    """Skip steps (a logged deviation) until the session is at ``step_id``."""
    current = view(api, sid)
    for _ in range(60):
        if current["step"]["id"] == step_id:
            return current
        current = act(api, sid, "skip", reason="e2e: go straight to the tablet's survey")
    raise AssertionError(f"session {sid} never reached {step_id}")


def pair(api: httpx.Client, sid: int) -> dict[str, Any]:
    return ok(api.post(f"/api/sessions/{sid}/tablet"))


def token_of(url: str) -> str:
    _, _, token = url.partition("#token=")
    assert token, url
    return token


def tablet_api(server: Server, sid: int, token: str | None, suffix: str, **kw: Any):
    headers = {} if token is None else {"Authorization": f"Bearer {token}"}
    method = "POST" if suffix == "answers" else "GET"
    return httpx.request(
        method, f"{server.base_url}/api/tablet/{sid}/{suffix}", headers=headers, timeout=10, **kw
    )


def stored(server: Server, sid: int, step: str) -> list[tuple[str, str, str, float | None]]:
    """The committed answer rows of one survey step: (instrument, item, raw, score)."""
    db = sqlite3.connect(f"file:{server.data_dir / 'soalab.db'}?mode=ro", uri=True)
    try:
        return db.execute(
            "SELECT instrument, item, raw, score FROM survey_responses "
            "WHERE session_id = ? AND step = ? ORDER BY id",
            (sid, step),
        ).fetchall()
    finally:
        db.close()


def tablet_context(browser: Browser, width: int = 1024, height: int = 768) -> BrowserContext:
    return browser.new_context(viewport={"width": width, "height": height}, has_touch=True)


def open_tablet(context: BrowserContext, url: str) -> tuple[Page, list[str]]:
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(url)
    return page, errors


def expect_question(page: Page, title: str, progress: str) -> None:
    expect(page.get_by_test_id("tablet-question")).to_be_visible(timeout=POLL_MS)
    expect(page.get_by_test_id("tablet-title")).to_have_text(title)
    expect(page.get_by_test_id("tablet-progress")).to_have_text(progress)


def tap(page: Page, item: str, value: str) -> None:
    option = page.get_by_test_id(f"option-{item}-{value}")
    option.tap()
    expect(option).to_have_attribute("aria-pressed", "true")


STATUS_JS = "document.querySelector('[data-testid=save-status]').textContent"

POST_ANSWERS_JS = """
async ([sid, token, bodies]) => Promise.all(bodies.map(async (body) => {
  const res = await fetch(`/api/tablet/${sid}/answers`, {
    method: "POST",
    headers: {Authorization: `Bearer ${token}`, "Content-Type": "application/json"},
    body: JSON.stringify(body),
  });
  return {status: res.status, body: await res.json()};
}))
"""


# -- pairing ------------------------------------------------------------------------------


def test_pairing_shows_waiting_then_the_demographics_once_the_experimenter_continues(
    browser: Browser, server: Server, api: httpx.Client
):
    sid = new_session(api)
    pairing = pair(api, sid)
    url = pairing["url"]
    assert url.startswith(f"{server.base_url}/tablet/{sid}#token=")
    # The QR code carries exactly this URL.
    assert pairing["qr_svg"].startswith("<svg")
    assert pairing["qr_svg"] == segno.make(url, error="m").svg_inline(scale=5, border=2)
    # Opened at 127.0.0.1, the panel is told a tablet cannot reach that address.
    assert pairing["warning"] and "loopback" in pairing["warning"]
    assert view(api, sid)["tablet"]["paired"] is True

    context = tablet_context(browser)
    page, errors = open_tablet(context, url)
    expect(page.get_by_test_id("tablet-waiting")).to_be_visible(timeout=POLL_MS)
    assert page.evaluate("window.soaTablet.state()") == "waiting"
    expect(page.get_by_test_id("submit-answers")).to_be_hidden()
    # The panel sees the tablet ask for its screen.
    assert view(api, sid)["tablet"]["last_seen_s"] is not None

    act(api, sid, "continue")
    expect_question(page, "About you", "Screen 1 of 1")
    assert page.evaluate("window.soaTablet.screenKey()") == f"{DEMOGRAPHICS_STEP}#demographics"
    expect(page.get_by_test_id("submit-answers")).to_be_disabled()
    for item in ("age_range", "gender", "race_ethnicity"):
        expect(page.get_by_test_id(f"option-{item}-declined")).to_have_attribute(
            "aria-pressed", "false"
        )
    assert not errors, errors
    context.close()


# -- answering ----------------------------------------------------------------------------


def test_saved_shows_only_after_the_server_committed_the_answers(
    browser: Browser, server: Server, api: httpx.Client
):
    sid = new_session(api)
    url = pair(api, sid)["url"]
    act(api, sid, "continue")
    context = tablet_context(browser)
    page, errors = open_tablet(context, url)
    expect_question(page, "About you", "Screen 1 of 1")

    tap(page, "age_range", "25-30")
    tap(page, "age_range", "31-35")  # a change of mind: one answer per item
    expect(page.get_by_test_id("option-age_range-25-30")).to_have_attribute("aria-pressed", "false")
    tap(page, "gender", "declined")
    expect(page.get_by_test_id("submit-answers")).to_be_disabled()  # one item left
    tap(page, "race_ethnicity", "asian")
    expect(page.get_by_test_id("submit-answers")).to_be_enabled()

    seen: dict[str, Any] = {}
    posts: list[str] = []

    def hold_answers(route) -> None:
        posts.append(route.request.post_data or "")
        seen["status_before"] = page.evaluate(STATUS_JS)
        seen["rows_before"] = stored(server, sid, DEMOGRAPHICS_STEP)
        response = route.fetch()  # the server answers once the rows are committed
        seen["rows_at_answer"] = stored(server, sid, DEMOGRAPHICS_STEP)
        seen["status_at_answer"] = page.evaluate(STATUS_JS)
        route.fulfill(response=response)

    page.route("**/api/tablet/*/answers", hold_answers)
    # A double tap sends the answers once: the first tap locks the form.
    page.get_by_test_id("submit-answers").dblclick()
    expect(page.get_by_test_id("save-status")).to_have_text("Saved", timeout=POLL_MS)

    assert len(posts) == 1, posts
    assert seen["status_before"] == "Saving…"
    assert seen["rows_before"] == []
    assert seen["status_at_answer"] == "Saving…"  # not "Saved" before the reply arrived
    assert seen["rows_at_answer"] == [
        ("demographics", "age_range", "31-35", None),
        ("demographics", "gender", "declined", None),
        ("demographics", "race_ethnicity", "asian", None),
    ]
    # The session moved on with the last screen, in the same transaction.
    after = view(api, sid)
    assert after["step"]["id"] == "teleop_training/intro"
    assert after["step_number"] == 3
    assert any(
        e["kind"] == "step_action" and e["detail"].get("action") == "survey_completed"
        for e in after["events"]
    )
    expect(page.get_by_test_id("tablet-waiting")).to_be_visible(timeout=POLL_MS)
    expect(page.get_by_test_id("save-status")).to_have_text("Saved")  # still says so
    # Minutes later, the next survey: a fresh screen that nobody has saved yet.
    skip_to(api, sid, ROUND_1_SURVEY)
    page.wait_for_function("window.soaTablet.state() === 'question'", timeout=POLL_MS)
    assert page.evaluate(STATUS_JS) == ""
    assert not errors, errors
    context.close()


# -- reload mid-survey --------------------------------------------------------------------


def test_a_reload_mid_survey_loses_nothing_saved(
    browser: Browser, server: Server, api: httpx.Client
):
    sid = new_session(api)
    url = pair(api, sid)["url"]
    at = skip_to(api, sid, ROUND_1_SURVEY)
    assert at["stage"] == "awaiting_tablet"
    context = tablet_context(browser)
    page, errors = open_tablet(context, url)
    expect_question(page, "Assistance", "Screen 1 of 2")
    tap(page, "more_assistance", "second")
    page.get_by_test_id("submit-answers").tap()
    expect(page.get_by_test_id("save-status")).to_have_text("Saved", timeout=POLL_MS)
    expect_question(page, "Your experience", "Screen 2 of 2")

    page.reload()
    expect_question(page, "Your experience", "Screen 2 of 2")
    assert page.evaluate("window.soaTablet.screenKey()") == f"{ROUND_1_SURVEY}#soa"
    assert stored(server, sid, ROUND_1_SURVEY) == [
        ("perception", "more_assistance", "second", None)
    ]

    # Half the screen, then a reload: the same screen again, nothing of it stored.
    tap(page, "obey", "4")
    tap(page, "control", "5")
    page.reload()
    expect_question(page, "Your experience", "Screen 2 of 2")
    expect(page.locator('button.option[aria-pressed="true"]')).to_have_count(0)
    assert len(stored(server, sid, ROUND_1_SURVEY)) == 1
    progress = view(api, sid)
    assert progress["step"]["id"] == ROUND_1_SURVEY
    assert progress["tablet"]["screen"] == {"answered": 1, "total": 2, "waiting_for": "soa"}

    for item, value in (("obey", "4"), ("control", "5"), ("intended", "2"), ("movement", "3")):
        tap(page, item, value)
    page.get_by_test_id("submit-answers").tap()
    expect(page.get_by_test_id("save-status")).to_have_text("Saved", timeout=POLL_MS)
    expect(page.get_by_test_id("tablet-waiting")).to_be_visible(timeout=POLL_MS)
    assert stored(server, sid, ROUND_1_SURVEY) == [
        ("perception", "more_assistance", "second", None),
        ("soa", "obey", "4", 4.0),
        ("soa", "control", "5", 5.0),
        ("soa", "intended", "2", 4.0),  # reverse-coded
        ("soa", "movement", "3", 3.0),
    ]
    assert view(api, sid)["step"]["id"] == "perception/round-2/trial-1"
    assert not errors, errors
    context.close()


# -- double submission --------------------------------------------------------------------


def test_the_same_answers_twice_are_stored_once_and_other_answers_refused(
    browser: Browser, server: Server, api: httpx.Client
):
    sid = new_session(api)
    url = pair(api, sid)["url"]
    token = token_of(url)
    act(api, sid, "continue")
    context = tablet_context(browser)
    page, errors = open_tablet(context, url)
    expect_question(page, "About you", "Screen 1 of 1")
    screen = tablet_api(server, sid, token, "screen").json()["screen"]
    body = {
        "screen_key": screen["key"],
        "instrument_hash": screen["instrument"]["hash"],
        "answers": {"age_range": "18-24", "gender": "woman", "race_ethnicity": "declined"},
    }
    # Two identical posts at once (a retry racing its original): one stores, one is a repeat.
    results = page.evaluate(POST_ANSWERS_JS, [sid, token, [body, body]])
    assert [r["status"] for r in results] == [200, 200], results
    assert sorted(r["body"]["duplicate"] for r in results) == [False, True]
    # Once more, after the step moved on: still a harmless repeat.
    [again] = page.evaluate(POST_ANSWERS_JS, [sid, token, [body]])
    assert again == {"status": 200, "body": {"saved": True, "duplicate": True}}
    # Other answers for the same screen are refused.
    other = {**body, "answers": {**body["answers"], "gender": "man"}}
    [refused] = page.evaluate(POST_ANSWERS_JS, [sid, token, [other]])
    assert refused["status"] == 409, refused
    assert "answered already" in refused["body"]["detail"]

    rows = stored(server, sid, DEMOGRAPHICS_STEP)
    assert [(item, raw) for _, item, raw, _ in rows] == [
        ("age_range", "18-24"),
        ("gender", "woman"),
        ("race_ethnicity", "declined"),
    ]
    assert view(api, sid)["step"]["id"] == "teleop_training/intro"
    # The page follows the server: the question is gone.
    expect(page.get_by_test_id("tablet-waiting")).to_be_visible(timeout=POLL_MS)
    assert not errors, errors
    context.close()


# -- tokens -------------------------------------------------------------------------------


def test_a_token_opens_its_own_session_only(browser: Browser, server: Server, api: httpx.Client):
    sid_a, sid_b = new_session(api), new_session(api)
    url_a = pair(api, sid_a)["url"]
    url_b = pair(api, sid_b)["url"]
    token_a, token_b = token_of(url_a), token_of(url_b)
    assert token_a != token_b
    context = tablet_context(browser)

    # Session A's tablet opening session B's page.
    page, errors = open_tablet(context, f"{server.base_url}/tablet/{sid_b}#token={token_a}")
    expect(page.get_by_test_id("tablet-error")).to_be_visible(timeout=POLL_MS)
    expect(page.get_by_test_id("tablet-error")).to_contain_text("not valid")
    assert page.evaluate("window.soaTablet.state()") == "unauthorized"
    expect(page.get_by_test_id("tablet-question")).to_be_hidden()
    # No token in the address: not paired.
    page.goto(f"{server.base_url}/tablet/{sid_b}")
    expect(page.get_by_test_id("tablet-error")).to_contain_text("not paired")
    assert page.evaluate("window.soaTablet.state()") == "unpaired"

    res = tablet_api(server, sid_b, token_a, "screen")
    assert res.status_code == 403, res.text
    assert "another session" in res.json()["detail"]
    assert tablet_api(server, sid_b, None, "screen").status_code == 401
    assert tablet_api(server, sid_b, "not-a-token", "screen").status_code == 401
    answers = {
        "screen_key": f"{DEMOGRAPHICS_STEP}#demographics",
        "instrument_hash": "x",
        "answers": {},
    }
    assert tablet_api(server, sid_b, None, "answers", json=answers).status_code == 401
    assert tablet_api(server, sid_b, token_a, "answers", json=answers).status_code == 403
    assert tablet_api(server, sid_b, token_b, "screen").json()["state"] == "waiting"

    # The tablet's token opens no experimenter route of this (non-loopback) service ...
    for path in (f"/api/sessions/{sid_a}", "/api/sessions", "/api/state", "/api/trials"):
        res = httpx.get(
            server.base_url + path, headers={"Authorization": f"Bearer {token_a}"}, timeout=10
        )
        assert res.status_code == 401, (path, res.text)
    res = httpx.post(
        f"{server.base_url}/api/sessions/{sid_a}/tablet",
        headers={"Authorization": f"Bearer {token_a}"},
        timeout=10,
    )
    assert res.status_code == 401
    # ... and the experimenter's secret is no tablet token.
    assert tablet_api(server, sid_a, SECRET, "screen").status_code == 401

    # Pairing again replaces the token: a tablet still holding the old one is told so.
    page.goto(url_a)
    expect(page.get_by_test_id("tablet-waiting")).to_be_visible(timeout=POLL_MS)
    url_a2 = pair(api, sid_a)["url"]
    expect(page.get_by_test_id("tablet-error")).to_contain_text("not valid", timeout=POLL_MS)
    assert tablet_api(server, sid_a, token_a, "screen").status_code == 401
    page.goto(url_a2)  # only the #token changes: the page starts afresh with it
    expect(page.get_by_test_id("tablet-waiting")).to_be_visible(timeout=POLL_MS)
    assert not errors, errors
    context.close()


# -- layout -------------------------------------------------------------------------------

MEASURE_JS = """
() => ({
  innerWidth: window.innerWidth,
  scrollWidth: document.documentElement.scrollWidth,
  buttons: [...document.querySelectorAll("button.option, [data-testid=submit-answers]")]
    .map((b) => {
      const r = b.getBoundingClientRect();
      return {id: b.dataset.testid, top: r.top, left: r.left, right: r.right, height: r.height};
    }),
})
"""


@pytest.fixture(scope="module")
def question_urls(api: httpx.Client, server: Server) -> dict[str, str]:
    """Tablet URLs of two sessions: one at the demographics, one at a round's SoA screen."""
    demo = new_session(api)
    demo_url = pair(api, demo)["url"]
    act(api, demo, "continue")
    soa = new_session(api)
    soa_url = pair(api, soa)["url"]
    skip_to(api, soa, ROUND_1_SURVEY)
    screen = tablet_api(server, soa, token_of(soa_url), "screen").json()["screen"]
    body = {
        "screen_key": screen["key"],
        "instrument_hash": screen["instrument"]["hash"],
        "answers": {"more_assistance": "equal"},
    }
    assert tablet_api(server, soa, token_of(soa_url), "answers", json=body).status_code == 200
    return {"demographics": demo_url, "soa": soa_url}


@pytest.mark.parametrize(
    ("orientation", "width", "height"), [("portrait", 768, 1024), ("landscape", 1024, 768)]
)
def test_touch_targets_fit_the_tablet_in_both_orientations(
    browser: Browser,
    question_urls: dict[str, str],
    tmp_path: Path,
    orientation: str,
    width: int,
    height: int,
):
    context = tablet_context(browser, width, height)
    for name, (title, items) in {
        "demographics": ("About you", 11 + 5 + 9),  # every option, "Prefer not to say" too
        "soa": ("Your experience", 4 * 5),
    }.items():
        page, errors = open_tablet(context, question_urls[name])
        expect(page.get_by_test_id("tablet-title")).to_have_text(title, timeout=POLL_MS)
        shot = tmp_path / f"tablet-{name}-{orientation}.png"
        page.screenshot(path=str(shot))  # what the participant sees first
        assert shot.stat().st_size > 0
        measured = page.evaluate(MEASURE_JS)
        assert measured["innerWidth"] == width
        assert measured["scrollWidth"] <= width, f"{name}: horizontal scroll ({measured})"
        buttons = measured["buttons"]
        assert len(buttons) == items + 1  # and Submit
        for b in buttons:
            assert b["height"] >= 48, f"{name} {orientation}: {b} is under 48 px tall"
            assert b["left"] >= 0 and b["right"] <= width, f"{name} {orientation}: {b} overflows"
        assert not errors, errors
        page.close()
    context.close()
