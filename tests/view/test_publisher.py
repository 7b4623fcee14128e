"""The publisher thread: rate, skipping, timing, failures, task changes; and the benchmark."""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np
import pytest

from backend.control.sample import Sample
from backend.view.bench import bench_view
from backend.view.displays import ExperimenterDisplay, ParticipantDisplay
from backend.view.frame import ViewFrame, frame_from_twin
from backend.view.publisher import ViewPublisher
from sim import scene as sim_scene
from sim.twin import Twin

from ._helpers import browser_nodes, make_frame


class MovingTwin:
    """Frames of a twin that moves a little between calls (as the control loop would)."""

    def __init__(self, twin: Twin) -> None:
        self.twin = twin
        self.calls = 0
        self.lock = threading.Lock()

    def __call__(self) -> ViewFrame:
        with self.lock:
            self.calls += 1
            k = self.calls
            v = 0.05 * np.array([math.sin(0.3 * k), math.cos(0.3 * k), 0.2])
            self.twin.step(v, 0.01)
            return make_frame(self.twin, alpha=0.5 + 0.4 * math.sin(0.1 * k), a_user=v)


def test_rate_outside_1_to_60_hz_is_refused() -> None:
    for rate in (0.5, 61.0, math.nan):
        with pytest.raises(ValueError, match="rate_hz"):
            ViewPublisher(lambda: None, (), rate_hz=rate)


def test_it_publishes_at_its_rate_and_reports_frame_update_times(
    participant: ParticipantDisplay, experimenter: ExperimenterDisplay, twin: Twin
) -> None:
    source = MovingTwin(twin)
    publisher = ViewPublisher(source, (participant, experimenter), rate_hz=20.0)
    publisher.start()
    time.sleep(1.0)
    publisher.stop()
    assert not publisher.running
    stats = publisher.frame_update_ms()
    assert 12 <= stats["frames"] <= 23, stats  # 20 expected (a loaded machine drops some)
    assert stats["count"] == stats["frames"]
    assert 0 < stats["p50"] <= stats["p95"] <= stats["max"]
    assert stats["errors"] == 0
    with pytest.raises(RuntimeError, match="already started"):
        publisher.start()


def test_none_and_repeated_frames_are_skipped(participant: ParticipantDisplay, twin: Twin) -> None:
    frame = make_frame(twin)
    frames = iter([None, frame, frame, make_frame(twin)])
    publisher = ViewPublisher(lambda: next(frames), (participant,))
    assert [publisher.publish_once() for _ in range(4)] == [False, True, False, False]
    stats = publisher.frame_update_ms()
    assert (stats["frames"], stats["skipped"], stats["count"]) == (1, 3, 1)
    assert math.isnan(ViewPublisher(lambda: None, ()).frame_update_ms()["p50"])


def test_a_failing_frame_is_logged_and_counted_and_the_thread_carries_on(
    participant: ParticipantDisplay, twin: Twin, caplog: pytest.LogCaptureFixture
) -> None:
    calls = {"n": 0}

    def flaky() -> ViewFrame:
        calls["n"] += 1
        if calls["n"] % 2:
            raise RuntimeError("the control side hiccuped")
        twin.step(np.array([0.02, 0.0, 0.0]), 0.01)
        return make_frame(twin)

    publisher = ViewPublisher(flaky, (participant,), rate_hz=60.0)
    with caplog.at_level(logging.ERROR, logger="backend.view.publisher"), publisher:
        time.sleep(0.4)
    stats = publisher.frame_update_ms()
    assert stats["errors"] >= 5 and stats["frames"] >= 5
    assert "the control side hiccuped" in caplog.text
    assert len(caplog.records) <= 6  # the first five, then one in a hundred


def test_a_new_model_rebuilds_both_displays(
    participant: ParticipantDisplay, experimenter: ExperimenterDisplay, twin: Twin
) -> None:
    publisher = ViewPublisher(lambda: make_frame(twin), (participant, experimenter))
    assert publisher.publish_once()
    twin.reset("golf_ball", "near")
    assert publisher.publish_once()
    for display in (participant, experimenter):
        assert display.scene.model is twin.model
        nodes = browser_nodes(display.port)
        assert display.scene.body_node(sim_scene.TEE_BODY) in nodes
        assert nodes["/twin/object/object_geom"]["type"] == "IcosphereMessage"
    assert publisher.frame_update_ms()["errors"] == 0


def test_frame_from_twin_with_and_without_a_sample(twin: Twin) -> None:
    bare = frame_from_twin(twin, None, None, show_alpha=False)
    assert bare.model is twin.model
    assert bare.xpos.shape == (twin.model.nbody, 3) and bare.xquat.shape == (twin.model.nbody, 4)
    assert math.isnan(bare.alpha) and np.isnan(bare.p_goal).all()
    assert np.allclose(bare.p_tcp, twin.tcp_position()) and not bare.a_user.any()
    before = bare.xpos.copy()
    twin.step(np.array([0.05, 0.0, 0.0]), 0.02)
    assert np.array_equal(bare.xpos, before), "the frame holds copies, not the twin's arrays"

    v = np.array([0.1, 0.0, 0.0])
    sample = Sample(
        tick=7,
        t=0.014,
        alpha=0.3,
        joy_x=1.0,
        joy_y=0.0,
        joy_twist=0.0,
        grasp_button=False,
        input_age=0.001,
        a_user=v,
        a_robot=-v,
        a_out=0.4 * v,
        v_sent=0.4 * v,
        v_measured=0.4 * v,
        theta_d=0.0,
        p_tcp=np.array([0.6, 0.0, 0.4]),
        quat_tcp=np.array([1.0, 0.0, 0.0, 0.0]),
        q=np.zeros(7),
        dq=np.zeros(7),
        gripper_opening=0.085,
        grasp_phase="idle",
        stale_input=False,
        speed_limited=False,
        workspace_limited=False,
        goal_limited=False,
    )
    frame = frame_from_twin(twin, sample, (0.79, 0.1, 0.1), show_alpha=True)
    assert frame.alpha == 0.3 and frame.show_alpha
    assert frame.a_user is v and np.allclose(frame.a_out, 0.4 * v)
    assert np.allclose(frame.p_tcp, (0.6, 0.0, 0.4)) and np.allclose(frame.p_goal, (0.79, 0.1, 0.1))


@pytest.mark.slow
def test_bench_view_reports_loop_and_frame_figures() -> None:
    figures = bench_view(0.6, baseline_s=0.3)
    # Two frames per view update: 500 Hz / (2 x 60 Hz), rounded down.
    assert figures["mode"] == "process" and figures["publish_every"] == 4
    assert figures["loop_alone_ticks"] > 50 and figures["loop_view_ticks"] > 150
    for phase in ("alone", "view"):
        assert 0 <= figures[f"loop_{phase}_late_ms_p50"] <= figures[f"loop_{phase}_late_ms_p99"]
        assert figures[f"loop_{phase}_jitter_ms_p99"] <= figures[f"loop_{phase}_jitter_ms_max"]
    assert figures["frames"] >= 5 and figures["frame_errors"] == 0
    assert figures["frame_update_ms_p50"] <= figures["frame_update_ms_p95"]
    assert 0 < figures["publish_us_p50"] <= figures["publish_us_max"]
    assert figures["viewer_bytes"] > 1_000_000  # both viewers got the meshes
