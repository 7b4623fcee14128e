"""The study's HTTP API: participants, sessions and their runner, tablet pairing, the tablet.

Against the real running service (twin, SQLite) on loopback, so no login is
needed; every refusal is checked for its status and for a message that says why.
"""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import pytest
import segno
from fastapi.testclient import TestClient

from backend.control.service import wait_until
from backend.main import create_app
from backend.study.instruments import INSTRUMENTS
from tests.api.conftest import make_settings

SEED = 1
_codes = itertools.count(1)


# -- helpers ------------------------------------------------------------------------------


def ok(res: Any, status: int = 200) -> Any:
    assert res.status_code == status, f"{res.request.method} {res.request.url}: {res.text}"
    return res.json()


def refused(res: Any, status: int, *words: str) -> str:
    """Assert a refusal with ``status`` whose message contains every one of ``words``."""
    assert res.status_code == status, res.text
    detail = res.json()["detail"]
    text = detail if isinstance(detail, str) else str(detail)
    for word in words:
        assert word in text, f"{word!r} not in {text!r}"
    return text


def enrol(client: TestClient, **extra: Any) -> dict[str, Any]:
    body = {"code": f"API{next(_codes):02d}", "seed": SEED, **extra}
    return ok(client.post("/api/participants", json=body), 201)


def new_session(client: TestClient) -> dict[str, Any]:
    participant = enrol(client)
    return ok(client.post("/api/sessions", json={"participant_id": participant["id"]}), 201)


def view(client: TestClient, sid: int) -> dict[str, Any]:
    return ok(client.get(f"/api/sessions/{sid}"))


def act(client: TestClient, sid: int, action: str, **extra: Any) -> Any:
    return client.post(f"/api/sessions/{sid}/actions", json={"action": action, **extra})


def skip_to(client: TestClient, sid: int, step_id: str) -> dict[str, Any]:
    current = view(client, sid)
    for _ in range(80):
        if current["step"] is not None and current["step"]["id"] == step_id:
            return current
        current = ok(act(client, sid, "skip", reason="test: go to the step"))
    raise AssertionError(f"session {sid} never reached {step_id}")


def pair(client: TestClient, sid: int) -> str:
    """Pair a tablet; its token."""
    url = ok(client.post(f"/api/sessions/{sid}/tablet"))["url"]
    return url.partition("#token=")[2]


def screen(client: TestClient, sid: int, token: str | None) -> Any:
    headers = {} if token is None else {"Authorization": f"Bearer {token}"}
    return client.get(f"/api/tablet/{sid}/screen", headers=headers)


def answer(client: TestClient, sid: int, token: str | None, body: dict[str, Any]) -> Any:
    headers = {} if token is None else {"Authorization": f"Bearer {token}"}
    return client.post(f"/api/tablet/{sid}/answers", json=body, headers=headers)


def answers_body(key: str, answers: dict[str, Any]) -> dict[str, Any]:
    instrument = INSTRUMENTS[key.partition("#")[2]]
    return {"screen_key": key, "instrument_hash": instrument.hash, "answers": answers}


DEMOGRAPHICS_KEY = "demographics/survey#demographics"
DEMOGRAPHICS = {"age_range": "41-45", "gender": "declined", "race_ethnicity": "white"}


# -- participants -------------------------------------------------------------------------


def test_enrol_draws_and_stores_the_plan(client: TestClient):
    p = enrol(client, notes="first visit")
    assert p["code"].startswith("API")
    assert p["seed"] == SEED
    assert p["notes"] == "first visit"
    assert p["plan_version"] >= 1
    assert p["steps_total"] > 30
    assert ok(client.get(f"/api/participants/{p['id']}")) == p
    drawn = enrol(client)  # no seed given: one is drawn
    assert drawn["seed"] == SEED
    random_seed = ok(client.post("/api/participants", json={"code": "API-random"}), 201)
    assert isinstance(random_seed["seed"], int) and random_seed["seed"] >= 0


@pytest.mark.parametrize(
    ("body", "words"),
    [
        ({"code": "P 07"}, ("pseudonym",)),
        ({"code": "Jane.Doe@example.org"}, ("pseudonym",)),
        ({"code": "Zoë"}, ("pseudonym",)),
        ({"code": "   "}, ("pseudonym",)),
        ({"code": ""}, ()),
        ({"code": "x" * 33}, ()),
        ({"code": "P99", "seed": -1}, ()),
        ({"code": "P99", "seed": 2**53}, ()),
        ({"code": "P99", "seed": "one"}, ()),
        ({"code": "P99", "notes": "x" * 2001}, ()),
        ({"code": "P99", "name": "Jane Doe"}, ("name",)),
        ({}, ("code",)),
    ],
)
def test_enrol_refuses_bad_input(client: TestClient, body: dict[str, Any], words: tuple[str]):
    refused(client.post("/api/participants", json=body), 422, *words)


def test_enrol_refuses_a_code_taken(client: TestClient):
    p = enrol(client)
    refused(client.post("/api/participants", json={"code": p["code"]}), 409, p["code"])


def test_participants_list_newest_first_with_sessions(client: TestClient):
    a = enrol(client)
    b = enrol(client)
    sid = ok(client.post("/api/sessions", json={"participant_id": b["id"]}), 201)["id"]
    listed = ok(client.get("/api/participants"))
    ids = [p["id"] for p in listed]
    assert ids.index(b["id"]) < ids.index(a["id"])
    mine = next(p for p in listed if p["id"] == b["id"])
    assert mine["sessions"] == [{"id": sid, "status": "active"}]
    assert "plan" not in mine


def test_unknown_participant(client: TestClient):
    refused(client.get("/api/participants/999999"), 404, "999999")
    assert client.get(f"/api/participants/{2**63}").status_code == 422
    assert client.get(f"/api/sessions/{2**63}").status_code == 422
    refused(client.get("/api/participants/999999/plan"), 404, "999999")
    assert client.get("/api/participants/abc").status_code == 422


def test_plan_route_gives_the_whole_plan_with_alphas(client: TestClient):
    p = enrol(client)
    plan = ok(client.get(f"/api/participants/{p['id']}/plan"))
    assert plan["seed"] == SEED
    assert len(plan["steps"]) == p["steps_total"]
    steps = {s["id"]: s for s in plan["steps"]}
    assert steps["demographics/welcome"]["kind"] == "instruction"
    assert steps["demographics/survey"]["instruments"] == ["demographics"]
    assert steps["perception/round-1/survey"]["instruments"] == ["perception", "soa"]
    # Unblinded, for the protocol's records: the perception test's alphas and deltas.
    assert steps["perception/round-2/trial-1"]["alpha"] == pytest.approx(0.1)
    assert steps["perception/round-2/trial-2"]["alpha"] == pytest.approx(0.5)
    assert len(plan["perception_rounds"]) == 5
    # The same seed draws the same plan.
    again = ok(client.get(f"/api/participants/{enrol(client)['id']}/plan"))
    assert again["steps"] == plan["steps"]


# -- sessions -----------------------------------------------------------------------------


def test_open_a_session(client: TestClient):
    p = enrol(client)
    s = ok(client.post("/api/sessions", json={"participant_id": p["id"]}), 201)
    assert s["participant_id"] == p["id"]
    assert s["status"] == "active"
    assert s["step_number"] == 1
    assert s["steps_total"] == p["steps_total"]
    assert s["step"]["id"] == "demographics/welcome"
    assert s["stage"] == "ready"
    assert "continue" in s["actions"] and "confirm" not in s["actions"]
    assert s["tablet"]["paired"] is False
    assert s["guidance"]["headline"]
    assert ok(client.get(f"/api/sessions/{s['id']}"))["id"] == s["id"]
    listed = {x["id"]: x for x in ok(client.get("/api/sessions"))}
    assert listed[s["id"]]["participant_code"] == p["code"]
    assert listed[s["id"]]["step_number"] == 1
    # One active session per participant.
    refused(client.post("/api/sessions", json={"participant_id": p["id"]}), 409, "active session")


@pytest.mark.parametrize(
    ("body", "status"),
    [
        ({"participant_id": 999999}, 404),
        ({"participant_id": 0}, 422),
        ({"participant_id": "x"}, 422),
        ({}, 422),
        ({"participant_id": 1, "plan": "mine"}, 422),
    ],
)
def test_open_a_session_refuses_bad_input(client: TestClient, body: dict[str, Any], status: int):
    assert client.post("/api/sessions", json=body).status_code == status


def test_unknown_session(client: TestClient):
    refused(client.get("/api/sessions/999999"), 404, "999999")
    refused(act(client, 999999, "continue"), 404, "999999")
    refused(client.post("/api/sessions/999999/tablet"), 404, "999999")
    assert client.get("/api/sessions/abc").status_code == 422


def test_actions_move_the_session_and_refuse_what_is_not_possible(client: TestClient):
    s = new_session(client)
    sid, rev = s["id"], s["revision"]
    # Not possible at an instruction: 409 with what to do instead.
    refused(act(client, sid, "confirm", success=True), 409, "nothing to confirm", "Continue")
    refused(act(client, sid, "start_trial"), 409, "cannot start a trial")
    refused(act(client, sid, "repeat"), 409, "cannot repeat")
    refused(act(client, sid, "rerun", reason="x"), 409, "cannot re-run")
    refused(act(client, sid, "stop_trial"), 409, "no trial")
    refused(act(client, sid, "resume"), 409, "not paused")
    refused(act(client, sid, "blind"), 409, "blinded already")
    # A deviation needs a reason.
    refused(act(client, sid, "skip"), 409, "needs a reason")
    refused(act(client, sid, "skip", reason="   "), 409, "needs a reason")
    refused(act(client, sid, "unblind"), 409, "needs a reason")
    assert view(client, sid)["revision"] == rev  # nothing moved

    # Malformed requests.
    for body in (
        {"action": "dance"},
        {"action": "trial_started"},  # reported by the system only
        {"action": "survey_completed"},
        {"action": "continue", "force": True},
        {"action": "continue", "revision": -1},
        {"action": "skip", "reason": "x" * 501},
        {},
    ):
        assert client.post(f"/api/sessions/{sid}/actions", json=body).status_code == 422, body

    # Pause: only resume (and the blinding switch) is possible.
    paused = ok(act(client, sid, "pause", revision=rev))
    assert paused["paused"] is True and paused["revision"] == rev + 1
    assert "resume" in paused["actions"] and "continue" not in paused["actions"]
    refused(act(client, sid, "continue"), 409, "paused")
    # A stale revision: someone else moved the session since.
    refused(act(client, sid, "resume", revision=rev), 409, "moved on", "reload")
    resumed = ok(act(client, sid, "resume", revision=rev + 1))
    assert resumed["paused"] is False

    at_survey = ok(act(client, sid, "continue", revision=resumed["revision"]))
    assert at_survey["step"]["id"] == "demographics/survey"
    assert at_survey["stage"] == "awaiting_tablet"
    assert at_survey["tablet"]["screen"] == {
        "answered": 0,
        "total": 1,
        "waiting_for": "demographics",
    }
    refused(act(client, sid, "continue"), 409, "tablet")

    skipped = ok(act(client, sid, "skip", reason="the participant declined the survey"))
    assert skipped["step"]["id"] == "teleop_training/intro"
    outline = {o["id"]: o["state"] for o in skipped["outline"]}
    assert outline["demographics/welcome"] == "done"
    assert outline["demographics/survey"] == "skipped"
    assert outline["teleop_training/intro"] == "current"
    deviation = next(e for e in skipped["events"] if e["kind"] == "deviation")
    assert deviation["detail"]["reason"] == "the participant declined the survey"


def test_a_completed_session(client: TestClient):
    s = new_session(client)
    sid = s["id"]
    token = pair(client, sid)
    current = s
    while current["status"] == "active":
        current = ok(act(client, sid, "skip", reason="test: skip everything"))
    assert current["step"] is None
    assert current["stage"] == "done"
    assert current["ended_at"] is not None
    assert not {"continue", "skip", "pause", "start_trial"} & set(current["actions"])
    assert ok(screen(client, sid, token))["state"] == "done"
    refused(act(client, sid, "continue"), 409, "completed")
    refused(act(client, sid, "skip", reason="x"), 409, "completed")
    refused(client.post(f"/api/sessions/{sid}/tablet"), 409, "completed")
    # A completed session leaves room for a new one.
    assert client.post("/api/sessions", json={"participant_id": s["participant_id"]}).is_success


# -- the tablet ---------------------------------------------------------------------------


def test_pairing_gives_a_url_and_its_qr_code(client: TestClient):
    sid = new_session(client)["id"]
    body = ok(client.post(f"/api/sessions/{sid}/tablet"))
    assert body["session_id"] == sid
    assert body["url"].startswith(f"http://127.0.0.1/tablet/{sid}#token=")
    assert body["qr_svg"] == segno.make(body["url"], error="m").svg_inline(scale=5, border=2)
    assert "cannot reach" in body["warning"]  # opened at 127.0.0.1: no tablet reaches that
    tablet = view(client, sid)["tablet"]
    assert tablet["paired"] is True and tablet["paired_at"] is not None
    # Pairing again replaces the token.
    old = body["url"].partition("#token=")[2]
    new = pair(client, sid)
    assert new != old
    refused(screen(client, sid, old), 401, "pair it again")
    assert ok(screen(client, sid, new))["state"] == "waiting"
    paired = [e for e in view(client, sid)["events"] if e["kind"] == "tablet_paired"]
    assert [e["detail"]["replaced"] for e in paired] == [True, False]


def test_tablet_tokens(client: TestClient):
    a, b = new_session(client)["id"], new_session(client)["id"]
    token_a, token_b = pair(client, a), pair(client, b)
    refused(screen(client, a, None), 401, "not paired")
    refused(screen(client, a, "nonsense"), 401, "not valid")
    refused(screen(client, b, token_a), 403, "another session")
    refused(screen(client, 999999, token_a), 403, "another session")
    refused(screen(client, 999999, "nonsense"), 401)
    refused(client.get(f"/api/tablet/{a}/screen", headers={"Authorization": token_a}), 401)
    refused(answer(client, a, None, answers_body(DEMOGRAPHICS_KEY, DEMOGRAPHICS)), 401)
    refused(answer(client, b, token_a, answers_body(DEMOGRAPHICS_KEY, DEMOGRAPHICS)), 403)
    waiting = ok(screen(client, a, token_a))
    assert waiting["state"] == "waiting" and "screen" not in waiting
    assert ok(screen(client, b, token_b))["state"] == "waiting"
    assert view(client, a)["tablet"]["last_seen_s"] is not None


def test_answers_are_checked_stored_once_and_move_the_session_on(client: TestClient):
    sid = new_session(client)["id"]
    token = pair(client, sid)
    good = answers_body(DEMOGRAPHICS_KEY, DEMOGRAPHICS)
    # Not open yet (the welcome step): 409.
    refused(answer(client, sid, token, good), 409, "not open now")
    ok(act(client, sid, "continue"))
    shown = ok(screen(client, sid, token))
    assert shown["state"] == "question"
    assert shown["screen"]["key"] == DEMOGRAPHICS_KEY
    assert (shown["screen"]["number"], shown["screen"]["total"]) == (1, 1)
    assert shown["screen"]["instrument"]["hash"] == INSTRUMENTS["demographics"].hash

    bad = [
        ({**DEMOGRAPHICS, "age_range": "17"}, ("age_range", "allowed")),
        ({"age_range": "18-24", "gender": "man"}, ("unanswered", "race_ethnicity")),
        ({**DEMOGRAPHICS, "height": "tall"}, ("unknown item", "height")),
        ({**DEMOGRAPHICS, "gender": 3}, ("gender",)),
    ]
    for answers, words in bad:
        refused(answer(client, sid, token, answers_body(DEMOGRAPHICS_KEY, answers)), 422, *words)
    for key in ("demographics/survey#soa", "nowhere#demographics", "demographics/welcome#x"):
        refused(answer(client, sid, token, {**good, "screen_key": key}), 422, "no question set")
    refused(answer(client, sid, token, {**good, "instrument_hash": "0" * 16}), 409, "reload")
    for body in ({**good, "extra": 1}, {**good, "answers": "yes"}, {"screen_key": "x"}):
        assert answer(client, sid, token, body).status_code == 422, body
    assert view(client, sid)["step"]["id"] == "demographics/survey"

    assert ok(answer(client, sid, token, good)) == {"saved": True, "duplicate": False}
    after = view(client, sid)
    assert after["step"]["id"] == "teleop_training/intro"
    assert ok(answer(client, sid, token, good)) == {"saved": True, "duplicate": True}
    other = answers_body(DEMOGRAPHICS_KEY, {**DEMOGRAPHICS, "gender": "woman"})
    refused(answer(client, sid, token, other), 409, "answered already")
    assert view(client, sid)["revision"] == after["revision"]
    assert ok(screen(client, sid, token))["state"] == "waiting"


def test_a_round_survey_is_two_screens_in_order(client: TestClient):
    sid = new_session(client)["id"]
    token = pair(client, sid)
    skip_to(client, sid, "perception/round-1/survey")
    first = ok(screen(client, sid, token))["screen"]
    assert first["key"] == "perception/round-1/survey#perception"
    assert (first["number"], first["total"]) == (1, 2)
    soa = answers_body("perception/round-1/survey#soa", {"obey": 1, "control": 2})
    soa["answers"].update(intended=3, movement="4")  # Likert values as numbers or strings
    refused(answer(client, sid, token, soa), 409, "'perception' first")
    choice = answers_body("perception/round-1/survey#perception", {"more_assistance": "first"})
    assert ok(answer(client, sid, token, choice))["duplicate"] is False
    second = ok(screen(client, sid, token))["screen"]
    assert second["key"] == "perception/round-1/survey#soa"
    assert (second["number"], second["total"]) == (2, 2)
    assert view(client, sid)["tablet"]["screen"]["waiting_for"] == "soa"
    # Paused, the tablet waits and nothing is accepted.
    ok(act(client, sid, "pause"))
    assert ok(screen(client, sid, token))["state"] == "waiting"
    refused(answer(client, sid, token, soa), 409, "not open now")
    ok(act(client, sid, "resume"))
    assert ok(answer(client, sid, token, soa)) == {"saved": True, "duplicate": False}
    assert view(client, sid)["step"]["id"] == "perception/round-2/trial-1"


# -- blinding -----------------------------------------------------------------------------


def test_perception_trials_are_blinded_in_the_trial_list(client: TestClient):
    s = new_session(client)
    sid = s["id"]
    at = skip_to(client, sid, "perception/round-2/trial-1")
    assert at["step"]["blinded"] is True
    assert at["step"]["alpha"] is None and at["step"]["delta"] is None
    assert "0.1" not in str(at["guidance"])

    running = ok(act(client, sid, "start_trial"))
    assert running["stage"] == "running"
    assert running["actions"][0] == "stop_trial"
    trial_id = running["trial_id"]
    live = ok(client.get("/api/state"))
    assert live["alpha"] is None and live["alpha_blinded"] is True
    ok(act(client, sid, "stop_trial"))
    assert wait_until(lambda: view(client, sid)["stage"] == "interrupted", 10.0)

    def listed() -> dict[str, Any]:
        trials = ok(client.get("/api/trials", params={"limit": 50}))
        return next(t for t in trials if t["id"] == trial_id)

    trial = listed()
    assert trial["phase"] == "perception"
    assert trial["status"] == "aborted"
    assert trial["blinded"] is True
    for field in ("alpha_initial", "alpha_mean", "alpha_std", "alpha_changes", "delta"):
        assert trial[field] is None, field
    assert ok(client.get(f"/api/trials/{trial_id}"))["alpha_initial"] is None

    refused(act(client, sid, "unblind"), 409, "needs a reason")
    unblinded = ok(act(client, sid, "unblind", reason="protocol audit"))
    assert unblinded["unblinded"] is True
    assert unblinded["step"]["alpha"] == pytest.approx(0.1)
    trial = listed()
    assert trial.get("blinded") is not True
    assert trial["alpha_initial"] == pytest.approx(0.1)
    assert trial["delta"] == pytest.approx(0.4)
    ok(act(client, sid, "blind"))
    assert listed()["alpha_initial"] is None

    # The interrupted trial: re-run (a logged deviation) or skip.
    refused(act(client, sid, "rerun"), 409, "needs a reason")
    rerun = ok(act(client, sid, "rerun", reason="the participant sneezed"))
    assert (rerun["stage"], rerun["attempt"]) == ("ready", 2)


def test_the_export_and_the_plan_wait_until_the_blind_test_is_over(tmp_path: Path):
    # A service of its own: other tests leave sessions of the shared one in the blind test.
    with TestClient(create_app(make_settings(tmp_path)), base_url="http://127.0.0.1") as client:
        _export_and_plan_wait_for_the_blind_test(client)


def _export_and_plan_wait_for_the_blind_test(client: TestClient) -> None:
    sid = new_session(client)["id"]
    pid = view(client, sid)["participant_id"]
    assert client.get("/api/export").status_code == 200
    listed = lambda: {x["id"]: x["alpha_blind"] for x in ok(client.get("/api/sessions"))}  # noqa: E731
    assert listed() == {sid: False}
    skip_to(client, sid, "perception/round-1/trial-1")
    assert listed() == {sid: True}  # what the panel's download button checks
    for path in ("/api/export", "/api/analysis", f"/api/participants/{pid}/plan"):
        res = client.get(path)
        assert res.status_code == 409, path
        assert f"session {sid} is in the blind perception test" in res.json()["detail"]
    ok(act(client, sid, "unblind", reason="the analysis needs the plan"))
    assert client.get(f"/api/participants/{pid}/plan").status_code == 200
    assert client.get("/api/export").status_code == 200
    ok(act(client, sid, "blind"))
    skip_to(client, sid, "final_training/intro")  # past the test: nothing left to hide
    assert client.get("/api/export").status_code == 200
    report = client.get("/api/analysis")
    assert report.status_code == 200
    assert report.headers["content-type"].startswith("text/html")


def test_goal_inference_chosen_at_enrolment_runs_and_is_recorded_with_the_trial(
    client: TestClient,
):
    participant = enrol(client, goal_inference=True)
    assert participant["options"]["preference_goal_inference"] is True
    assert participant["options"]["preference_alpha_cap"] == "none"
    sid = ok(client.post("/api/sessions", json={"participant_id": participant["id"]}), 201)["id"]
    # Before the final training the goal is known, as in the paper.
    at = skip_to(client, sid, "assist_training/cylinder-near")
    assert (at["step"]["goal_source"], at["step"]["goal_candidates"]) == ("known", [])

    at = skip_to(client, sid, "final_training/1")
    step = at["step"]
    own = f"{step['task']}/{step['goal']}"
    other = "golf_ball" if step["task"] == "cylinder" else "cylinder"
    assert step["goal_source"] == "inferred"
    assert step["goal_candidates"] == [own, f"{other}/{step['goal']}"]
    assert "goal inference" in at["guidance"]["placement"]

    running = ok(act(client, sid, "start_trial"))
    trial_id = running["trial_id"]
    ok(act(client, sid, "stop_trial"))
    assert wait_until(lambda: view(client, sid)["stage"] != "running", 10.0)
    trial = ok(client.get(f"/api/trials/{trial_id}"))
    assert trial["goal_source"] == "inferred"
    assert trial["goal_candidates"] == f"{own} {other}/{step['goal']}"
    assert 0.0 < trial["goal_threshold"] < 1.0
    assert trial["alpha_cap"] == "none"


def test_the_paper_protocol_is_recorded_as_the_goal_known(client: TestClient):
    participant = enrol(client)
    assert participant["options"]["preference_goal_inference"] is False
    sid = ok(client.post("/api/sessions", json={"participant_id": participant["id"]}), 201)["id"]
    skip_to(client, sid, "final_training/1")
    trial_id = ok(act(client, sid, "start_trial"))["trial_id"]
    ok(act(client, sid, "stop_trial"))
    assert wait_until(lambda: view(client, sid)["stage"] != "running", 10.0)
    trial = ok(client.get(f"/api/trials/{trial_id}"))
    assert (trial["goal_source"], trial["goal_candidates"]) == ("known", None)
