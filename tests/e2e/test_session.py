"""A whole participant session, from enrolment to export and analysis, in the real panel and tablet.

The server runs in rehearsal mode: the scripted participant drives every trial
on the twin, on a clock 8x faster than real time. The experimenter's part is
played by clicking the panel's buttons, the participant's answers by tapping
the tablet page in a second browser page; the export's counts must match the
plan. With ``SOALAB_SCREENSHOT_DIR`` set, the panel and the tablet are
photographed on the way (the README's pictures).
"""

from __future__ import annotations

import csv
import io
import os
import re
import time
import zipfile
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from playwright.sync_api import Browser, Page

from backend.analysis.run import analyze_export
from backend.study.plan import draw_plan
from tests.e2e.conftest import Server, start_server

SEED = 20261213
SPEED = 8
SESSION_TIMEOUT_S = 900.0
SHOTS = os.environ.get("SOALAB_SCREENSHOT_DIR")


@pytest.fixture(scope="module")
def rehearsal_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    root = tmp_path_factory.mktemp("session")
    srv = start_server(
        root / "data",
        root / "server.log",
        env={"SOALAB_REHEARSAL": "true", "SOALAB_REHEARSAL_SPEED": str(SPEED)},
    )
    yield srv
    code = srv.stop()
    assert code == 0, f"server exited with {code} on SIGTERM:\n{srv.log()}"


def _shot(page: Page, name: str, **kwargs: Any) -> None:
    if SHOTS:
        Path(SHOTS).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(SHOTS) / f"{name}.png"), **kwargs)


def _csv(zf: zipfile.ZipFile, name: str) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(zf.read(name).decode())))


def _answer_tablet(tablet: Page, answered: Counter[str], shots: set[str]) -> None:
    """Answer the question set on screen (first option of each item; declines age)."""
    key = tablet.evaluate("window.soaTablet.screenKey()")
    inst = key.split("#")[1]
    if inst in ("demographics", "soa") and inst not in shots:
        shots.add(inst)
        _shot(tablet, f"tablet-{inst}")
    items = tablet.locator("[data-testid^=option-]").evaluate_all(
        "els => els.map(e => e.dataset.testid)"
    )
    seen: set[str] = set()
    for first_option in items:
        item = first_option.removeprefix("option-").rsplit("-", 1)[0]
        if item in seen:
            continue
        choice = first_option
        if inst == "demographics" and item == "age_range":
            choice = "option-age_range-declined"
        elif inst == "soa":
            choice = f"option-{item}-4"
        tablet.get_by_test_id(choice).click()
        seen.add(item)
    tablet.get_by_test_id("submit-answers").click()
    tablet.wait_for_function(
        "k => window.soaTablet.screenKey() !== k || window.soaTablet.state() !== 'question'",
        arg=key,
        timeout=30_000,
    )
    answered[inst] += 1


def test_a_whole_session_from_enrolment_to_export(
    rehearsal_server: Server, browser: Browser, tmp_path: Path
):
    srv = rehearsal_server
    plan = draw_plan(SEED)
    panel = browser.new_page(viewport={"width": 1500, "height": 1000})
    if not SHOTS:
        # The 3D view is covered by the panel's own test; rendering it in software here
        # would only take the CPU the 8x clock needs.
        panel.route(re.compile(r"/view/experimenter/"), lambda r: r.abort())
    panel.goto(srv.base_url + "/")
    panel.get_by_test_id("enrol-code").fill("P01")
    panel.get_by_test_id("enrol-seed").fill(str(SEED))
    panel.get_by_test_id("enrol").click()
    panel.get_by_test_id("participant-P01").click()
    panel.wait_for_selector("[data-testid=session]:not([hidden])")
    panel.get_by_test_id("pair").click()
    url = panel.get_by_test_id("pair-link").get_attribute("href", timeout=10_000)
    assert url and "#token=" in url
    tablet = browser.new_page(viewport={"width": 768, "height": 1024}, has_touch=True)
    tablet.goto(url)
    tablet.wait_for_function("window.soaTablet && window.soaTablet.state() === 'waiting'")

    def view() -> dict[str, Any]:
        return panel.evaluate("window.soaStudy.view()")

    def click(testid: str) -> None:
        rev = view()["revision"]
        panel.get_by_test_id(testid).click()
        panel.wait_for_function("r => window.soaStudy.view().revision > r", arg=rev)

    answered: Counter[str] = Counter()
    shots: set[str] = set()
    trials_started = 0
    deadline = time.monotonic() + SESSION_TIMEOUT_S
    while True:
        assert time.monotonic() < deadline, f"session stuck at {view()['stage']}:\n{view()}"
        v = view()
        if v["status"] == "completed":
            break
        stage, step = v["stage"], v["step"]
        if step["phase"] == "perception":  # blind: neutral labels, no alpha anywhere
            assert step["alpha"] is None and step["delta"] is None
            assert "α blind" in panel.get_by_test_id("session-trial").inner_text() or (
                step["kind"] != "trial"
            )
        if stage == "ready" and step["kind"] == "instruction":
            if step["id"] == "assist_training/intro":
                _shot(panel, "panel-script")
            click("act-continue")
        elif stage == "ready":
            click("act-start_trial")
            trials_started += 1
        elif stage == "running":
            if step["id"] == "perception/round-1/trial-1" and "panel-blind" not in shots:
                shots.add("panel-blind")
                _shot(panel, "panel-blind")
            panel.wait_for_timeout(200)
        elif stage == "review":
            # The experimenter agrees with the twin (a failed grasp is an outcome too).
            assert v["proposed_success"] is not None, f"no verdict at {step['id']}"
            click("act-confirm-yes" if v["proposed_success"] else "act-confirm-no")
        elif stage == "confirmed":
            click("act-continue")
        elif stage == "awaiting_tablet":
            state = tablet.evaluate("window.soaTablet.state()")
            if state == "question":
                _answer_tablet(tablet, answered, shots)
            else:
                tablet.wait_for_timeout(200)
        else:
            pytest.fail(f"unexpected stage {stage} at {step['id']}: {v['guidance']}")

    tablet.wait_for_function("window.soaTablet.state() === 'done'", timeout=10_000)
    n_trials = sum(s.kind == "trial" for s in plan.steps)
    assert trials_started == n_trials == 31
    assert answered == {"demographics": 1, "perception": 5, "soa": 5}

    res = httpx.get(srv.base_url + "/api/export", timeout=120)
    assert res.status_code == 200
    with zipfile.ZipFile(io.BytesIO(res.content)) as zf:
        participants = _csv(zf, "participants.csv")
        sessions = _csv(zf, "sessions.csv")
        trials = _csv(zf, "trials.csv")
        responses = _csv(zf, "survey_responses.csv")
        perception = _csv(zf, "perception.csv")
        events = _csv(zf, "events.csv")
        codebook = _csv(zf, "codebook.csv")
        samples_header = zf.open("samples.csv").readline().decode()
    assert [(p["code"], p["seed"], p["age_range"]) for p in participants] == [
        ("P01", str(SEED), "declined")
    ]
    assert [(s["participant_code"], s["status"]) for s in sessions] == [("P01", "completed")]
    phases = Counter(t["phase"] for t in trials)
    assert phases == {
        "teleop_training": 5,
        "assist_training": 4,
        "perception": 10,
        "final_training": 4,
        "preference": 8,
    }
    assert all(t["status"] == "ok" for t in trials)
    assert all(t["success_confirmed"] == t["grasp_success"] != "" for t in trials)
    assert sum(t["data_collection"] == "1" for t in trials) == 8
    by_step = {t["step"]: t for t in trials}
    for r in plan.perception_rounds:
        first = by_step[f"perception/round-{r.round}/trial-1"]
        second = by_step[f"perception/round-{r.round}/trial-2"]
        assert float(first["alpha_initial"]) == pytest.approx(r.alpha_first)
        assert float(second["alpha_initial"]) == pytest.approx(r.alpha_second)
        assert first["alpha_mode"] == second["alpha_mode"] == "fixed"
        assert (first["pair_position"], second["pair_position"]) == ("1", "2")
    prefs = [(t["task"], t["goal"]) for t in trials if t["phase"] == "preference"]
    assert prefs == [(c.task, c.goal) for c in plan.preference_trials]
    assert len(perception) == 5
    assert all(p["answer"] == "first" for p in perception)  # the first option, every round
    assert sum(p["correct"] == "1" for p in perception) == sum(
        r.correct_answer == "first" for r in plan.perception_rounds
    )
    soa = [r for r in responses if r["instrument"] == "soa"]
    assert len(soa) == 20
    for r in soa:  # every SoA answer was 4: Intended is reverse-coded
        assert r["raw"] == "4"
        assert float(r["score"]) == (2.0 if r["item"] == "intended" else 4.0)
        assert r["trial_id"] == by_step[f"perception/round-{r['round']}/trial-2"]["id"]
    assert Counter(r["instrument"] for r in responses) == {
        "demographics": 3,
        "perception": 5,
        "soa": 20,
    }
    assert not any(e["kind"] == "deviation" for e in events)
    assert sum(e["kind"] == "survey_saved" for e in events) == 11
    assert samples_header.startswith("trial_id,tick,")
    files = {row["file"] for row in codebook}
    assert {
        "participants.csv",
        "sessions.csv",
        "trials.csv",
        "survey_responses.csv",
        "perception.csv",
        "events.csv",
        "samples.csv",
    } <= files

    # The analysis of this export: one participant, every SoA answer the same (4), so the
    # tests have not enough data, and the rest is the plan's.
    archive = tmp_path / "export.zip"
    archive.write_bytes(res.content)
    results = analyze_export(archive, tmp_path / "report")
    assert results["participants"] == 1
    assert [r["n"] for r in results["rq1"]["by_delta"]] == [1, 1, 1, 1, 1]
    assert sum(r["correct"] for r in results["rq1"]["by_delta"]) == sum(
        r.correct_answer == "first" for r in plan.perception_rounds
    )
    for item in ("obey", "control", "intended", "movement"):
        entry = results["rq2"]["items"][item]
        assert [a["n"] for a in entry["by_alpha"]] == [1, 1, 1, 1, 1]
        assert entry["kruskal"]["H"] is None
        assert entry["kruskal"]["reason"].startswith("not enough data")
    assert results["rq3"]["reason"].startswith("not enough data")  # the SoA mean is constant
    assert results["rq5"]["trials"] == results["rq6"]["trials"] == 8
    assert results["what_was_used"]["sessions"] == {"complete": 1, "incomplete": 0}

    # The panel's Analysis: the report of the database, in a new tab.
    with panel.context.expect_page(timeout=120_000) as opened:
        panel.get_by_test_id("analysis").click()
    report = opened.value
    report.wait_for_load_state(timeout=120_000)
    report.get_by_text("What was used").wait_for(timeout=120_000)
    assert "RQ6" in report.content()
