"""A whole participant session in the real panel and tablet, on the Kortex driver's code path.

The server runs ``--robot gen3-emulator`` in rehearsal mode: the scripted
participant drives every trial through the Gen3 driver (twists at 40 Hz, the
gripper in position mode) against the Kortex emulator, in real time (the
emulated arm has no faster clock). Every grasp's verdict is the driver's, from
the gripper's position: stopped before fully closed means the object is
between the fingers. The experimenter confirms each verdict in the panel, the
participant answers on the tablet; the export must match the plan.
"""

from __future__ import annotations

import io
import re
import sqlite3
import time
import zipfile
from collections import Counter
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from playwright.sync_api import Browser

from backend.robots.gen3 import Gen3Config
from backend.study.plan import draw_plan
from tests.e2e.conftest import Server, start_server
from tests.e2e.test_session import SEED, _answer_tablet, _csv

#: Real time: 31 trials of 10-25 s each (7 min in all on an idle machine), on a loaded one.
SESSION_TIMEOUT_S = 1800.0
#: No step takes this long even on a loaded machine (a trial is at most 25 s): stuck.
STEP_STALL_S = 240.0
#: Each page action's limit: on a loaded machine a page may wait long for the CPU.
PAGE_TIMEOUT_MS = 120_000


@pytest.fixture(scope="module")
def emulator_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    root = tmp_path_factory.mktemp("gen3-session")
    srv = start_server(
        root / "data",
        root / "server.log",
        env={"SOALAB_ROBOT": "gen3-emulator", "SOALAB_REHEARSAL": "true"},
        timeout_s=300.0,  # a loaded machine: imports, models, the view process
    )
    yield srv
    code = srv.stop()
    assert code == 0, f"server exited with {code} on SIGTERM:\n{srv.log()}"


def test_a_whole_session_runs_on_the_gen3_emulator_with_grasps_judged_by_the_gripper(
    emulator_server: Server, browser: Browser
):
    srv = emulator_server
    health = httpx.get(srv.base_url + "/api/health", timeout=10).json()
    assert health["robot"] == "gen3-emulator"
    plan = draw_plan(SEED)
    panel = browser.new_page(viewport={"width": 1500, "height": 1000})
    panel.set_default_timeout(PAGE_TIMEOUT_MS)
    # The 3D view is covered elsewhere; drawing it in software takes the CPU the loop needs.
    panel.route(re.compile(r"/view/experimenter/"), lambda r: r.abort())
    panel.goto(srv.base_url + "/")
    panel.get_by_test_id("enrol-code").fill("G01")
    panel.get_by_test_id("enrol-seed").fill(str(SEED))
    panel.get_by_test_id("enrol").click()
    panel.get_by_test_id("participant-G01").click()
    panel.wait_for_selector("[data-testid=session]:not([hidden])")
    panel.get_by_test_id("pair").click()
    url = panel.get_by_test_id("pair-link").get_attribute("href")
    assert url and "#token=" in url
    tablet = browser.new_page(viewport={"width": 768, "height": 1024}, has_touch=True)
    tablet.set_default_timeout(PAGE_TIMEOUT_MS)
    tablet.goto(url)
    tablet.wait_for_function("window.soaTablet && window.soaTablet.state() === 'waiting'")

    def view() -> dict[str, Any]:
        return panel.evaluate("window.soaStudy.view()")

    def click(testid: str) -> None:
        # The button's own click event: the pointer's way in is the twin's session test's,
        # and on a loaded machine a pointer click can wait minutes for the page's turn.
        rev = view()["revision"]
        panel.get_by_test_id(testid).dispatch_event("click")
        panel.wait_for_function("r => window.soaStudy.view().revision > r", arg=rev)

    answered: Counter[str] = Counter()
    verdicts: list[bool] = []
    trials_started = 0
    started = time.monotonic()
    deadline = started + SESSION_TIMEOUT_S
    last_seen: tuple[str, str] | None = None
    seen_at = started
    while True:
        v = view()
        now = time.monotonic()
        assert now < deadline and now - seen_at < STEP_STALL_S, (
            f"session stuck at {v['stage']} for {now - seen_at:.0f} s (tablet: "
            f"{tablet.evaluate('window.soaTablet.state()')}, screen "
            f"{tablet.evaluate('window.soaTablet.screenKey()')}):\n{v}\n"
            f"server log:\n{srv.log()[-4000:]}"
        )
        if v["status"] == "completed":
            break
        stage, step = v["stage"], v["step"]
        if (stage, step["id"]) != last_seen:  # progress, shown with a failure's output
            last_seen, seen_at = (stage, step["id"]), now
            print(f"{now - started:7.1f} s  {step['id']}  {stage}", flush=True)
        if stage == "ready" and step["kind"] == "instruction":
            click("act-continue")
        elif stage == "ready":
            click("act-start_trial")
            trials_started += 1
        elif stage == "running":
            panel.wait_for_timeout(500)
        elif stage == "review":
            assert v["proposed_success"] is not None, f"no verdict at {step['id']}"
            verdicts.append(bool(v["proposed_success"]))
            click("act-confirm-yes" if v["proposed_success"] else "act-confirm-no")
        elif stage == "confirmed":
            click("act-continue")
        elif stage == "awaiting_tablet":
            if tablet.evaluate("window.soaTablet.state()") == "question":
                _answer_tablet(tablet, answered, set())
            else:
                tablet.wait_for_timeout(200)
        else:
            pytest.fail(f"unexpected stage {stage} at {step['id']}: {v['guidance']}")

    tablet.wait_for_function("window.soaTablet.state() === 'done'")
    assert trials_started == sum(s.kind == "trial" for s in plan.steps) == 31
    assert answered == {"demographics": 1, "perception": 5, "soa": 5}
    assert any(verdicts), "no grasp on the emulator succeeded"

    res = httpx.get(srv.base_url + "/api/export", timeout=120)
    assert res.status_code == 200
    with zipfile.ZipFile(io.BytesIO(res.content)) as zf:
        sessions = _csv(zf, "sessions.csv")
        trials = _csv(zf, "trials.csv")
    assert [(s["participant_code"], s["status"]) for s in sessions] == [("G01", "completed")]
    assert len(trials) == 31
    assert all(t["status"] == "ok" for t in trials)
    assert all(t["success_confirmed"] == t["grasp_success"] != "" for t in trials)
    assert sum(t["grasp_success"] == "1" for t in trials) == sum(verdicts)

    # Every trial ran on the Kortex driver at its 40 Hz, and its grasp ended by the
    # gripper: the driver's last gripper command closed it, and a success stopped it
    # short of closed (the object between the fingers).
    db = sqlite3.connect(srv.data_dir / "soalab.db")
    try:
        rows = db.execute("select robot, control_rate_hz from trials").fetchall()
        assert set(rows) == {("gen3-emulator", 40.0)}
        openings = db.execute(
            "select t.grasp_success, s.gripper_opening from trials t join samples s "
            "on s.trial_id = t.id where s.tick = (select max(tick) from samples "
            "where trial_id = t.id)"
        ).fetchall()
    finally:
        db.close()
    assert len(openings) == 31
    # Stopped on the object: short of the driver's "closed on nothing" position (an empty
    # close in the twin ends at 99.6 % of the stroke) and closed from fully open. A fingertip
    # pinch of the golf ball can stop a few millimetres from closed and still hold it.
    cfg = Gen3Config()
    closed_empty_m = cfg.gripper_stroke_m * (1.0 - cfg.closed_empty_percent / 100.0)
    held = [o for success, o in openings if success]
    assert held and all(closed_empty_m < o < 0.08 for o in held), openings
