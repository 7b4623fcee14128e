"""The participant's display and the experimenter's view, as a browser receives them."""

from __future__ import annotations

import math
import socket

import mujoco
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from backend.view.displays import (
    EXPERIMENTER_CAMERA,
    PARTICIPANT_CAMERA,
    ExperimenterDisplay,
    ParticipantDisplay,
    alpha_percent,
    monitor_html,
)
from backend.view.probe import ViserProbe
from sim.twin import Twin

from ._helpers import (
    HOST,
    alpha_bar,
    browser_nodes,
    browser_state,
    close,
    make_frame,
    monitor_state,
    pose_of,
)


def gui_state(display: ParticipantDisplay) -> tuple[bool, float, str]:
    """(visible, bar value, text) of the alpha monitor as a new browser gets it."""
    return alpha_bar(browser_state(display.port))


@pytest.mark.parametrize(
    ("alpha", "value", "text"),
    [
        (0.0, 0.0, "0 %"),
        (0.42, 42.0, "42 %"),
        (1.0, 100.0, "100 %"),
        (1.7, 100.0, "100 %"),
        (-0.2, 0.0, "0 %"),
        (math.inf, 100.0, "100 %"),
        (math.nan, 0.0, "–"),
    ],
)
def test_the_bar_shows_alpha_times_100_clamped_and_a_dash_for_nan(
    participant: ParticipantDisplay, alpha: float, value: float, text: str
) -> None:
    participant.set_alpha(alpha)
    visible, bar, content = gui_state(participant)
    assert visible
    assert bar == pytest.approx(value)
    assert text in content
    assert alpha_percent(0.3337) == pytest.approx(33.37)


def test_hiding_alpha_hides_bar_and_text_and_sends_no_value(
    participant: ParticipantDisplay, twin: Twin
) -> None:
    participant.set_alpha(0.8)
    participant.show_alpha = False
    visible, bar, content = gui_state(participant)
    assert (visible, bar) == (False, 0.0)
    assert "80" not in content
    participant.show_alpha = True
    assert gui_state(participant)[:2] == (True, 80.0)
    # Frames carry show_alpha too (the perception test's hidden alpha).
    assert participant.apply(make_frame(twin, alpha=0.3, show_alpha=False))
    assert participant.show_alpha is False
    assert gui_state(participant)[:2] == (False, 0.0)


def test_overlays_reach_the_experimenter_and_never_the_participant(
    participant: ParticipantDisplay, experimenter: ExperimenterDisplay, twin: Twin
) -> None:
    with ViserProbe(HOST, participant.port) as watcher:
        watcher.initial_state()
        frame = make_frame(twin, a_user=(0.1, 0, 0), a_robot=(0, 0.05, 0), a_out=(0.05, 0.025, 0))
        assert participant.apply(frame)
        assert experimenter.apply(frame)
        live = watcher.read_for(0.3)  # what the participant's open browser got meanwhile
    assert all(not m.get("name", "").startswith("/overlay") for m in live)
    assert not {"ArrowMessage", "IcosphereMessage"} & {m["type"] for m in live}
    p_nodes, e_nodes = browser_nodes(participant.port), browser_nodes(experimenter.port)
    overlays = {"/overlay/a_user", "/overlay/a_robot", "/overlay/a_out", "/overlay/p_goal"}
    assert overlays <= set(e_nodes)
    assert not [n for n in p_nodes if n.startswith("/overlay")]
    assert not [m for m in p_nodes.values() if m["type"] == "ArrowMessage"]
    # Both show the same twin.
    twin_nodes = {n for n in e_nodes if n.startswith("/twin")}
    assert twin_nodes == {n for n in p_nodes if n.startswith("/twin")}
    assert len(twin_nodes) > 40


def test_arrows_start_at_the_tcp_scaled_1_m_per_m_s_and_hide_when_zero(
    experimenter: ExperimenterDisplay, twin: Twin
) -> None:
    frame = make_frame(twin, a_user=(0.1, 0.0, 0.0), a_robot=(0.0, 0.0, 0.0), a_out=(0, 0, -0.05))
    experimenter.apply(frame)
    messages = browser_state(experimenter.port, with_arrays=True)

    def arrow(name: str) -> tuple[bool, np.ndarray, np.ndarray]:
        """Visibility and world start/end of an arrow, from its node pose and points."""
        node = f"/overlay/{name}"
        visible, points = False, np.zeros((2, 3))
        for m in messages:
            if m.get("name") != node:
                continue
            if m["type"] == "SetSceneNodeVisibilityMessage":
                visible = m["visible"]
            elif m["type"] == "SceneNodeUpdateMessage" and "points" in m["updates"]:
                points = np.asarray(m["updates"]["points"], dtype=float).reshape(2, 3)
        position, wxyz = pose_of(messages, node)
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, wxyz)
        start, end = (position + rot.reshape(3, 3) @ p for p in points)
        return visible, start, end

    p = frame.p_tcp
    visible, start, end = arrow("a_user")
    assert visible and close(start, p, 1e-6)
    assert close(end, p + np.array([0.1, 0.0, 0.0]), 1e-6)
    visible, start, end = arrow("a_out")
    assert visible and close(start, p, 1e-6) and close(end - start, (0, 0, -0.05), 1e-6)
    assert arrow("a_robot")[0] is False  # zero vector: hidden
    # Any direction, also straight back (the half-turn case).
    for v in ((-0.07, 0.0, 0.0), (0.02, -0.03, 0.04)):
        experimenter.apply(make_frame(twin, a_user=v))
        messages = browser_state(experimenter.port, with_arrays=True)
        visible, start, end = arrow("a_user")
        assert visible and close(end - start, v, 1e-6), v
    # Zeroing a_user hides it; a NaN goal hides the marker.
    experimenter.apply(make_frame(twin, a_user=(0, 0, 0), p_goal=None))
    assert experimenter.arrows["a_user"].visible is False
    assert experimenter.goal_marker.visible is False


def test_the_goal_marker_stands_at_p_goal(experimenter: ExperimenterDisplay, twin: Twin) -> None:
    experimenter.apply(make_frame(twin, p_goal=(0.7, -0.1, 0.12)))
    messages = browser_state(experimenter.port)
    position = [m for m in messages if m["type"] == "SetPositionMessage"]
    goal = [m["position"] for m in position if m["name"] == "/overlay/p_goal"]
    assert goal and close(goal[-1], (0.7, -0.1, 0.12))
    assert experimenter.goal_marker.visible


def test_an_unchanged_frame_sends_nothing(participant: ParticipantDisplay, twin: Twin) -> None:
    assert participant.apply(make_frame(twin, alpha=0.25))
    assert not participant.apply(make_frame(twin, alpha=0.25))
    assert participant.apply(make_frame(twin, alpha=0.26))


def test_new_browsers_start_from_the_default_cameras(
    participant: ParticipantDisplay, experimenter: ExperimenterDisplay
) -> None:
    for display, camera in ((participant, PARTICIPANT_CAMERA), (experimenter, EXPERIMENTER_CAMERA)):
        messages = browser_state(display.port)
        position = [m for m in messages if m["type"] == "SetCameraPositionMessage"][-1]
        look_at = [m for m in messages if m["type"] == "SetCameraLookAtMessage"][-1]
        assert position["initial"] and close(position["position"], camera.position)
        assert close(look_at["look_at"], camera.look_at)
    # Behind the base (x < 0), above the table, looking at the objects' area.
    assert PARTICIPANT_CAMERA.position[0] < 0 < PARTICIPANT_CAMERA.position[2]
    assert 0.6 <= PARTICIPANT_CAMERA.look_at[0] <= 0.85


def test_a_busy_port_is_skipped_and_the_port_taken_is_reported(twin: Twin) -> None:
    with socket.socket() as blocker:
        blocker.bind((HOST, 0))
        blocker.listen()
        busy = blocker.getsockname()[1]
        display = ParticipantDisplay(twin.model, host=HOST, port=busy)
        try:
            assert display.port != busy
            assert display.port == display.server.get_port() > busy
            assert display.url == f"http://{HOST}:{display.port}"
        finally:
            display.stop()
    display.stop()  # idempotent


def test_arrow_scale_must_be_positive(twin: Twin) -> None:
    with pytest.raises(ValueError, match="arrow_scale_s"):
        ExperimenterDisplay(twin.model, host=HOST, port=0, arrow_scale_s=0.0)


def test_a_display_that_fails_to_build_stops_its_server() -> None:
    # (The autouse fixture checks that no server thread is left running.)
    with pytest.raises(AttributeError):
        ParticipantDisplay(None, host=HOST, port=0)


def test_goal_inference_is_drawn_for_the_experimenter_and_never_the_participant(
    participant: ParticipantDisplay, experimenter: ExperimenterDisplay, twin: Twin
) -> None:
    from dataclasses import replace  # noqa: PLC0415

    from backend.view.frame import padded_belief  # noqa: PLC0415

    candidates = [(0.67, -0.12, 0.1), (0.67, 0.12, 0.07)]
    posterior, points = padded_belief((0.15, 0.85), candidates)
    frame = replace(make_frame(twin), goal_posterior=posterior, goal_candidates=points)
    with ViserProbe(HOST, participant.port) as watcher:
        watcher.initial_state()
        participant.apply(frame)
        assert experimenter.apply(frame)
        live = watcher.read_for(0.3)
    assert not [m for m in live if "goal" in str(m.get("name", ""))]
    assert not [m for m in live if "posterior" in str(m.get("updates", ""))]
    messages = browser_state(experimenter.port)
    shown = {
        m["name"]: m["position"]
        for m in messages
        if m["type"] == "SetPositionMessage" and m["name"].startswith("/overlay/goal_candidate")
    }
    assert close(shown["/overlay/goal_candidate_1"], candidates[0])
    assert close(shown["/overlay/goal_candidate_2"], candidates[1])
    assert [m.visible for m in experimenter.candidate_markers] == [True, True, False]
    texts = [str(m.get("updates", {}).get("_markdown", "")) for m in messages]
    assert "goal posterior: 1: 0.15 · 2: **0.85**" in texts
    # off again: the markers hide
    experimenter.apply(make_frame(twin, alpha=0.3))
    assert not any(m.visible for m in experimenter.candidate_markers)


@given(st.floats(allow_nan=True, allow_infinity=True))
def test_the_monitor_shows_the_whole_percent_in_bar_and_number_and_nothing_when_hidden(
    alpha: float,
) -> None:
    percent = alpha_percent(alpha)
    shown = None if percent is None else round(percent)
    visible, bar, text = monitor_state(monitor_html(shown, visible=True))
    assert visible
    if shown is None:
        assert (bar, text) == (0.0, "–")
    else:
        assert 0 <= shown <= 100
        assert bar == shown and text == f"{shown} %"
    hidden = monitor_html(shown, visible=False)
    assert monitor_state(hidden) == (False, 0.0, "")
    assert "%" not in hidden.split("</style>")[-1]  # no number, no bar reaches the page
