"""A rated trial's broken record in the real panel: "Record not whole", re-run, a waiting tablet.

The server runs in rehearsal mode (the scripted participant drives the trial on the
twin). The session is skipped through the API to a perception round's second trial;
the panel starts and confirms it, so the round's survey is next and the tablet shows
its questions. Then the last samples of that trial are deleted from the server's
SQLite database, as a lost batch of the writer would leave it: the service checks
the record each time the panel or the tablet asks, so the panel says what is wrong
and offers the re-run, and the tablet goes back to its waiting screen. The re-run
(with a reason) takes the session back to the trial's step. With
``SOALAB_SCREENSHOT_DIR`` set, the session card is photographed (README's picture).

The clock runs only ``SPEED`` times faster than the wall, as in
``tests/study/test_record_before_survey.py``: faster, a loaded two-core machine can
stall the loop and the record is then not whole for real.
"""

from __future__ import annotations

import os
import re
import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import Browser, Page, expect

from tests.e2e.conftest import Server, start_server
from tests.e2e.test_tablet import act, new_session
from tests.e2e.test_tablet import view as api_view

SPEED = 2
TRIAL = "perception/round-1/trial-2"
SURVEY = "perception/round-1/survey"
#: Samples deleted from the end of the trial's record.
LOST = 300
#: Page waits: the machine's two cores are shared.
WAIT_MS = 120_000
SHOTS = os.environ.get("SOALAB_SCREENSHOT_DIR")


@pytest.fixture(scope="module")
def rehearsal_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    root = tmp_path_factory.mktemp("record-check")
    srv = start_server(
        root / "data",
        root / "server.log",
        timeout_s=300.0,
        env={"SOALAB_REHEARSAL": "true", "SOALAB_REHEARSAL_SPEED": str(SPEED)},
    )
    yield srv
    code = srv.stop()
    assert code == 0, f"server exited with {code} on SIGTERM:\n{srv.log()}"


def _panel_view(panel: Page) -> dict[str, Any]:
    return panel.evaluate("window.soaStudy.view()")


def _click(panel: Page, testid: str) -> dict[str, Any]:
    """Click one of the session's action buttons; the panel's next view."""
    rev = _panel_view(panel)["revision"]
    panel.get_by_test_id(testid).click(timeout=WAIT_MS)
    panel.wait_for_function("r => window.soaStudy.view().revision > r", arg=rev, timeout=WAIT_MS)
    return _panel_view(panel)


def _wait_stage(panel: Page, stage: str) -> dict[str, Any]:
    panel.wait_for_function(
        "s => { const v = window.soaStudy.view(); return v && v.stage === s; }",
        arg=stage,
        timeout=WAIT_MS,
    )
    return _panel_view(panel)


def _run_to_survey(panel: Page) -> int:
    """Start the trial from the panel, confirm the twin's verdict: the survey is next."""
    view = _click(panel, "act-start_trial")
    assert view["step"]["id"] == TRIAL
    view = _wait_stage(panel, "review")
    trial_id = int(view["trial_id"])
    _click(panel, "act-confirm-yes" if view["proposed_success"] else "act-confirm-no")
    view = _wait_stage(panel, "awaiting_tablet")
    assert view["step"]["id"] == SURVEY
    return trial_id


def _rerun(panel: Page, reason: str) -> dict[str, Any]:
    panel.get_by_test_id("reason").fill(reason)
    return _click(panel, "act-rerun")


def test_a_broken_record_shows_in_the_panel_and_keeps_the_tablet_waiting(
    rehearsal_server: Server, browser: Browser
):
    srv = rehearsal_server
    with srv.api() as api:
        sid = new_session(api)
        for _ in range(60):  # each skip is a logged deviation
            if api_view(api, sid)["step"]["id"] == TRIAL:
                break
            act(api, sid, "skip", reason="dry run: straight to the perception test")

    panel = browser.new_page(viewport={"width": 1500, "height": 1000})
    errors: list[str] = []
    panel.on("pageerror", lambda exc: errors.append(str(exc)))
    # The experimenter's 3D view is not under test: its WebGL would only take the CPU.
    panel.route(re.compile(r"/view/experimenter/"), lambda r: r.abort())
    panel.goto(srv.base_url + "/", timeout=WAIT_MS)
    code = _participant_code(srv, sid)
    panel.get_by_test_id(f"participant-{code}").click(timeout=WAIT_MS)
    panel.wait_for_function(
        "id => { const v = window.soaStudy.view(); return v && v.id === id; }",
        arg=sid,
        timeout=WAIT_MS,
    )
    assert _panel_view(panel)["step"]["id"] == TRIAL
    panel.get_by_test_id("pair").click()
    url = panel.get_by_test_id("pair-link").get_attribute("href", timeout=WAIT_MS)
    assert url and "#token=" in url
    tablet = browser.new_page(viewport={"width": 1024, "height": 768}, has_touch=True)
    tablet.goto(url, timeout=WAIT_MS)
    tablet.wait_for_function(
        "window.soaTablet && window.soaTablet.state() === 'waiting'", timeout=WAIT_MS
    )

    # The trial, run until its record is whole (a stall of the loaded machine is re-run).
    record = panel.get_by_test_id("session-record")
    runs = [_run_to_survey(panel)]
    while not _panel_view(panel)["record_check"]["whole"] and len(runs) < 3:
        expect(record).to_contain_text("Record not whole: ", timeout=WAIT_MS)
        _rerun(panel, "the machine stalled the loop")
        runs.append(_run_to_survey(panel))
    check = _panel_view(panel)["record_check"]
    assert check["whole"] is True, check
    trial_id = runs[-1]
    assert [t["trial_id"] for t in check["trials"]] == [trial_id]
    expect(record).to_be_hidden()
    assert "act-rerun" not in _action_testids(panel)
    # A whole record: the tablet shows the round's questions.
    expect(tablet.get_by_test_id("tablet-question")).to_be_visible(timeout=WAIT_MS)

    # The last LOST samples never committed, as a lost batch of the writer leaves it.
    db = sqlite3.connect(srv.data_dir / "soalab.db", timeout=60)
    try:
        with db:
            (n,) = db.execute(
                "SELECT count(*) FROM samples WHERE trial_id = ? AND before_start = 0",
                (trial_id,),
            ).fetchone()
            assert n > LOST + 100, n
            db.execute("DELETE FROM samples WHERE trial_id = ? AND tick >= ?", (trial_id, n - LOST))
    finally:
        db.close()

    # The panel says what is wrong and offers the re-run; the tablet waits.
    words = f"only {n - LOST} of the {n} samples the loop recorded are committed"
    expect(record).to_be_visible(timeout=WAIT_MS)
    expect(record).to_contain_text(f"Record not whole: trial {trial_id} (", timeout=WAIT_MS)
    expect(record).to_contain_text(words)
    expect(panel.get_by_test_id("session-headline")).to_contain_text("not whole")
    expect(panel.get_by_test_id("act-rerun")).to_be_visible()
    assert _action_testids(panel)[0] == "act-rerun"
    tablet.wait_for_function("window.soaTablet.state() === 'waiting'", timeout=WAIT_MS)
    expect(tablet.get_by_test_id("tablet-question")).to_be_hidden()
    if SHOTS:
        Path(SHOTS).mkdir(parents=True, exist_ok=True)
        panel.get_by_test_id("session").screenshot(path=str(Path(SHOTS) / "panel-record-check.png"))

    # The re-run, with a reason: back to the trial's step at its next attempt.
    after = _rerun(panel, "the record of the trial is not whole")
    at = (after["step"]["id"], after["stage"], after["attempt"])
    assert at == (TRIAL, "ready", len(runs) + 1)
    assert after["record_check"] is None
    expect(record).to_be_hidden(timeout=WAIT_MS)
    deviations = [e["detail"] for e in after["events"] if e["kind"] == "deviation"]
    assert any(
        d["deviation"] == "record_not_whole" and words in (d.get("problem") or "")
        for d in deviations
    ), deviations
    tablet.wait_for_function("window.soaTablet.state() === 'waiting'", timeout=WAIT_MS)
    assert errors == []


def _participant_code(srv: Server, sid: int) -> str:
    with srv.api() as api:
        res = api.get(f"/api/sessions/{sid}")
        assert res.status_code == 200, res.text
        return str(res.json()["participant_code"])


def _action_testids(panel: Page) -> list[str]:
    return (
        panel.get_by_test_id("session-actions")
        .locator("button")
        .evaluate_all("els => els.map(e => e.dataset.testid)")
    )
