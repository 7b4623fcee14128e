"""The views in their own process, fed through shared memory, as a browser receives them."""

from __future__ import annotations

import json
import logging
import math
import multiprocessing
import os
import signal
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from backend.view.probe import ViserProbe, created_nodes
from backend.view.process import ViewProcess, ViewStartError, max_bodies, publish_every_for
from sim import scene as sim_scene
from sim.tasks import TASK_NAMES
from sim.twin import Twin

from ._helpers import HOST, alpha_bar, browser_nodes, browser_state, close, wait_until, world_pose

OVERLAYS = {"/overlay/a_user", "/overlay/a_robot", "/overlay/a_out", "/overlay/p_goal"}
GOAL = np.array([0.79, 0.10, 0.10])


def segments() -> set[str]:
    return set(os.listdir("/dev/shm"))


def children() -> set[int | None]:
    return {p.pid for p in multiprocessing.active_children()}


def tick(alpha: float, a_user: tuple[float, float, float], p_tcp: np.ndarray) -> SimpleNamespace:
    """What the view reads of a control tick's sample."""
    v = np.asarray(a_user, dtype=float)
    return SimpleNamespace(
        alpha=alpha, p_tcp=p_tcp, a_user=v, a_robot=-0.5 * v, a_out=0.5 * v, goal_posterior=()
    )


def drive(
    view: ViewProcess,
    twin: Twin,
    steps: int = 40,
    *,
    alpha: float = 0.5,
    a_user: tuple[float, float, float] = (0.05, 0.0, 0.0),
    goal: np.ndarray | None = GOAL,
) -> None:
    """Move the twin (10 ms a step) and publish a frame after each step, as the loop would."""
    for k in range(steps):
        v = 0.06 * np.array([math.sin(0.2 * k), math.cos(0.2 * k), 0.3])
        twin.step(v, 0.01)
        assert view.publish(twin, tick(alpha, a_user, twin.tcp_position()), goal)


def settled(view: ViewProcess) -> bool:
    """Whether the view process's displays were handed the newest frame written."""
    # (a view too busy to answer in time has no figures yet: not settled, ask again)
    return view.stats().get("last_frame_shown") == view.channel.frames_written


@pytest.fixture(scope="module")
def view() -> Iterator[ViewProcess]:
    """One view process for the tests that only feed it (starting one takes seconds)."""
    v = ViewProcess.open(
        host=HOST, participant_port=0, experimenter_port=0, rate_hz=60.0, task="cylinder"
    )
    yield v
    v.stop()


def test_the_participant_display_follows_the_twin_and_shows_alpha(
    view: ViewProcess, twin: Twin
) -> None:
    with ViserProbe(HOST, view.participant_port, with_arrays=False) as browser:
        browser.initial_state()
        # Two bursts, each shown before the next: the view takes the newest frame when it
        # polls, so one fast burst may be shown as a single frame.
        drive(view, twin, steps=20, alpha=0.2)
        assert wait_until(lambda: settled(view))
        drive(view, twin, alpha=0.37)
        assert wait_until(lambda: settled(view))
        live = browser.read_for(0.3)
    moved = {m["name"] for m in live if m["type"] == "SetOrientationMessage"}
    assert len({n for n in moved if "_link" in n}) >= 5, moved  # the arm's links turned
    assert not [m for m in live if m.get("name", "").startswith("/overlay")]
    # A browser opening now sees the twin where it is and alpha as 37 %.
    assert view.stats()["alpha_shown"] == pytest.approx(0.37)
    messages = browser_state(view.participant_port)
    for body in ("bracelet_link", sim_scene.OBJECT_BODY):
        pos, quat = world_pose(twin.model, messages, body)
        b = twin.model.body(body).id
        assert close(pos, twin.data.xpos[b], 2e-4), body
        assert close(np.abs(quat), np.abs(twin.data.xquat[b]), 1e-3), body
    visible, value, text = alpha_bar(messages)
    assert visible and value == pytest.approx(37.0) and "37 %" in text
    stats = view.stats()
    assert stats["alive"] and stats["publishing"] and stats["task"] == "cylinder"
    assert stats["frame_update_ms"]["frames"] >= 2 and stats["frame_update_ms"]["errors"] == 0
    assert 0 < stats["frame_update_ms"]["p50"] <= stats["frame_update_ms"]["p95"]
    assert stats["frames_dropped"] == stats["publish_errors"] == stats["frames_mismatched"] == 0


def test_overlays_reach_the_experimenter_and_never_the_participant(
    view: ViewProcess, twin: Twin
) -> None:
    with ViserProbe(HOST, view.participant_port, with_arrays=False) as browser:
        browser.initial_state()
        drive(view, twin, a_user=(0.1, 0.0, 0.0))
        drive(view, twin, steps=5, a_user=(0.0, 0.08, 0.0), goal=np.array([0.7, -0.1, 0.12]))
        assert wait_until(lambda: settled(view))
        live = browser.read_for(0.3)
    assert not [m for m in live if m.get("name", "").startswith("/overlay")]
    assert not {"ArrowMessage", "IcosphereMessage"} & {m["type"] for m in live}
    assert not [n for n in browser_nodes(view.participant_port) if n.startswith("/overlay")]
    messages = browser_state(view.experimenter_port)
    assert set(created_nodes(messages)) >= OVERLAYS
    goal = [
        m["position"] for m in messages if m.get("name") == "/overlay/p_goal" and "position" in m
    ]
    assert goal and close(goal[-1], (0.7, -0.1, 0.12))
    a_user = [m for m in messages if m.get("name") == "/overlay/a_user"]
    visible = [m["visible"] for m in a_user if m["type"] == "SetSceneNodeVisibilityMessage"]
    assert visible and visible[-1] is True
    position = [m["position"] for m in a_user if m["type"] == "SetPositionMessage"]
    assert close(position[-1], twin.tcp_position(), 1e-4)  # the arrow starts at the TCP


def test_hidden_alpha_sends_no_value(view: ViewProcess, twin: Twin) -> None:
    view.show_alpha = lambda: False  # read at each published frame
    try:
        drive(view, twin, steps=5, alpha=0.81)
        assert wait_until(lambda: settled(view))
        assert view.stats()["show_alpha"] is False
        visible, value, text = alpha_bar(browser_state(view.participant_port))
        assert (visible, value) == (False, 0.0) and "81" not in text
    finally:
        view.show_alpha = True
    drive(view, twin, steps=5, alpha=0.81)
    assert wait_until(lambda: settled(view))
    assert view.stats()["show_alpha"] is True
    assert alpha_bar(browser_state(view.participant_port))[:2] == (True, 81.0)


def test_a_task_change_rebuilds_the_scene(view: ViewProcess, twin: Twin) -> None:
    drive(view, twin, steps=3)
    assert wait_until(lambda: settled(view))
    rebuilds = view.stats()["rebuilds"]
    twin.reset("golf_ball", "near")
    drive(view, twin, steps=3)
    assert wait_until(lambda: settled(view))
    assert view.stats()["task"] == "golf_ball"
    assert view.stats()["rebuilds"] == rebuilds + 1
    for port in (view.participant_port, view.experimenter_port):
        nodes = browser_nodes(port)
        assert nodes["/twin/object/object_geom"]["type"] == "IcosphereMessage"
        assert "/twin/tee/tee_stem" in nodes
    twin.reset("cylinder", "far")
    drive(view, twin, steps=3)
    assert wait_until(lambda: settled(view))
    assert view.stats()["task"] == "cylinder"
    nodes = browser_nodes(view.participant_port)
    assert "/twin/tee" not in nodes
    assert nodes["/twin/object/object_geom"]["type"] == "CylinderMessage"
    assert view.stats()["frames_mismatched"] == 0


def test_a_killed_view_is_reported_and_publishing_carries_on(
    twin: Twin, caplog: pytest.LogCaptureFixture
) -> None:
    view = ViewProcess.open(host=HOST, participant_port=0, experimenter_port=0, task="cylinder")
    name = view.channel.name
    try:
        drive(view, twin, steps=3)
        assert view.pid is not None
        os.kill(view.pid, signal.SIGKILL)
        assert wait_until(lambda: not view.alive)
        with caplog.at_level(logging.ERROR, logger="backend.view.process"):
            stats = view.stats()
        assert (stats["alive"], stats["exitcode"]) == (False, -signal.SIGKILL)
        assert stats["frame_update_ms"] is None and not stats["publishing"]
        assert "died" in caplog.text
        drive(view, twin, steps=20)  # the control thread's writes go on, into memory
        assert view.publish_errors == 0
    finally:
        view.stop()
    assert name not in segments()


def test_a_view_that_fails_to_start_says_why_and_leaves_nothing(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    before, running = segments(), children()
    monkeypatch.setenv("MENAGERIE_ROOT", str(tmp_path / "nowhere"))  # (the child's models)
    with pytest.raises(ViewStartError, match=r"ModelUnavailableError.*MENAGERIE_ROOT"):
        ViewProcess.open(host=HOST, participant_port=0, experimenter_port=0, bodies=24)
    assert segments() <= before
    assert children() <= running


def test_a_view_that_does_not_come_up_in_time_is_ended() -> None:
    before, running = segments(), children()
    # Not an address of this machine: viser retries ports, then waits forever.
    with pytest.raises(ViewStartError, match=r"within 2 s.*203\.0\.113\.1"):
        ViewProcess.open(host="203.0.113.1", participant_port=0, start_timeout_s=2.0)
    assert segments() <= before
    assert children() <= running


def test_settings_are_checked_before_anything_starts() -> None:
    for kwargs in ({"rate_hz": 0.5}, {"publish_every": 0}, {"task": "teapot"}):
        with pytest.raises(ValueError, match=next(iter(kwargs))):
            ViewProcess.open(**kwargs)  # type: ignore[arg-type]
    assert publish_every_for(500.0, 30.0) == 8
    assert publish_every_for(500.0, 60.0) == 4
    assert publish_every_for(100.0, 60.0) == 1
    assert max_bodies() == max(sim_scene.build_model(t).nbody for t in TASK_NAMES)


def test_a_blind_experimenter_gets_no_alpha_and_no_command_arrows(
    view: ViewProcess, twin: Twin
) -> None:
    """The perception test: alpha, and the arrows whose blend shows it, stay off both views."""

    def experimenter() -> tuple[str, bool]:
        messages = browser_state(view.experimenter_port)
        text = json.dumps(messages, default=str)  # the alpha label, wherever viser keeps it
        a_out = [
            m["visible"]
            for m in messages
            if m.get("name") == "/overlay/a_out" and m["type"] == "SetSceneNodeVisibilityMessage"
        ]
        return text, bool(a_out) and a_out[-1]

    view.alpha_blind = lambda: True  # read at each published frame
    try:
        drive(view, twin, steps=5, alpha=0.63, a_user=(0.08, 0.0, 0.0))
        assert wait_until(lambda: settled(view))
        text, arrows = experimenter()
        assert "0.63" not in text and not arrows
        assert "63" not in alpha_bar(browser_state(view.participant_port))[2]
    finally:
        view.alpha_blind = False
    drive(view, twin, steps=5, alpha=0.63, a_user=(0.08, 0.0, 0.0))
    assert wait_until(lambda: settled(view))
    text, arrows = experimenter()
    assert "0.63" in text and arrows
