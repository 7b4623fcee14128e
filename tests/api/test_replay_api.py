"""Replay from the panel, through the API: what ``POST /api/replay`` refuses, and why.

The replay page itself (opened, scrubbed, played) is checked in a browser by
``tests/e2e/test_replay_panel.py``.
"""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient


def test_no_replay_page_before_one_is_opened(client: TestClient):
    res = client.get("/view/replay/")
    assert res.status_code == 404
    assert "choose Replay" in res.json()["detail"]


@pytest.mark.parametrize(
    ("trials", "words"),
    [
        ([], "at least 1"),
        ([1, 2, 3], "at most 2"),
        ([4, 4], "two different trials"),
        ([0], "positive"),
        ([2**63], "at most 2^63 - 1"),
    ],
)
def test_a_bad_request_is_refused_with_why(client: TestClient, trials, words):
    res = client.post("/api/replay", json={"trials": trials})
    assert res.status_code == 422, res.text
    assert words in res.text


def test_an_unknown_trial_is_not_found(client: TestClient):
    res = client.post("/api/replay", json={"trials": [999]})
    assert res.status_code == 404
    assert res.json()["detail"] == "no trial 999"


def test_a_running_trial_is_refused_until_it_has_ended(client: TestClient):
    res = client.post(
        "/api/trials",
        json={"task": "cylinder", "goal": "near", "alpha_mode": "fixed", "alpha": 0.5},
    )
    assert res.status_code == 201, res.text
    trial_id = res.json()["id"]
    try:
        res = client.post("/api/replay", json={"trials": [trial_id]})
        assert res.status_code == 409
        assert "still running" in res.json()["detail"]
    finally:
        assert client.post("/api/trials/current/stop", json={"status": "ok"}).status_code == 200
