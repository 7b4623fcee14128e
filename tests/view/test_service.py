"""The view service beside a real 500 Hz control loop on the twin: in its own process
(what the server runs) and on threads of this one (for comparison)."""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
from types import SimpleNamespace

import numpy as np

from backend.control.loop import ControlLoop, RealTimeClock
from backend.control.service import ControlService
from backend.inputs.state import InputState, LatestInput
from backend.robots.twin import TwinRobot
from backend.storage.recorder import NullRecorder
from backend.view.process import ViewProcess
from backend.view.service import InProcessViewService, TwinFrameSource, ViewService
from sim.tasks import goal_position

from ._helpers import browser_nodes, browser_state, wait_until


class NoStore:
    """A trial store for a service that runs no trial."""

    def create_trial(self, *args: object, **kwargs: object) -> int:
        raise AssertionError("no trial in these tests")

    def add_event(self, *args: object, **kwargs: object) -> None:
        pass


def test_the_view_process_follows_a_running_control_service() -> None:
    assert ViewService is ViewProcess  # what backend.runtime starts
    service = ControlService(TwinRobot(), NoStore())  # type: ignore[arg-type]
    settings = SimpleNamespace(viser_port=0, viser_experimenter_port=0, view_rate_hz=30.0)
    service.start()
    try:
        view = ViewService.start(service, settings)
        try:
            assert view.publish_every == 8  # 500 Hz / (2 x 30 Hz)
            assert wait_until(lambda: view.channel.frames_written > 20)
            # frame_update_ms is None while the process is too busy to answer (see stats)
            assert wait_until(lambda: (view.stats()["frame_update_ms"] or {}).get("frames", 0) >= 1)
            stats = view.stats()
            assert stats["alive"] and stats["responding"] and stats["publishing"]
            assert stats["participant_port"] != stats["experimenter_port"]
            assert stats["task"] == "cylinder" and stats["alpha_shown"] == service.loop.alpha
            assert stats["publish_errors"] == 0
            service.reset_scene("golf_ball", "near")  # on the control thread, between ticks
            assert wait_until(lambda: view.stats()["task"] == "golf_ball")
            assert wait_until(lambda: "/twin/tee" in browser_nodes(view.participant_port))
        finally:
            view.stop()
        # Nothing is left: no process, no shared memory; stats say so; stop is idempotent.
        assert view.channel.name not in os.listdir("/dev/shm")
        assert view.pid not in {p.pid for p in multiprocessing.active_children()}
        stats = view.stats()
        assert (stats["alive"], stats["exitcode"], stats["frame_update_ms"]) == (False, 0, None)
        view.stop()
        assert not view.publish(service.robot.twin, None, None)  # nothing written, no raise
        written = view.channel.frames_written
        assert wait_until(lambda: service.loop.latest is not None)
        tick = service.loop.latest.tick  # type: ignore[union-attr]
        assert wait_until(lambda: service.loop.latest.tick > tick + 50)  # type: ignore[union-attr]
        assert view.channel.frames_written == written  # the listener stays, as a no-op
        assert service.running
    finally:
        service.shutdown()


def test_the_in_process_views_follow_a_running_control_loop() -> None:
    robot = TwinRobot()
    robot.connect()
    robot.reset("cylinder", "far")
    box = LatestInput()
    loop = ControlLoop(
        robot,
        box,
        NullRecorder(),
        goal_position("cylinder", "far"),
        clock=RealTimeClock(),
        on_tick=lambda s: box.put(
            InputState(x=0.3, y=0.8, twist=0.0, grasp=False, alpha=0.25, t_read=s.t)
        ),
    )
    box.put(InputState(x=0.3, y=0.8, twist=0.0, grasp=False, alpha=0.25, t_read=0.0))
    runner = threading.Thread(target=lambda: loop.run(duration_s=1.5), daemon=True)
    settings = SimpleNamespace(viser_port=0, viser_experimenter_port=0, view_rate_hz=30.0)
    service = SimpleNamespace(robot=robot, loop=loop)
    view = InProcessViewService.start(service, settings)
    try:
        runner.start()
        time.sleep(0.8)
        stats = view.stats()
        assert stats["participant_port"] != stats["experimenter_port"]
        assert stats["publishing"]
        assert stats["frame_update_ms"]["frames"] >= 10
        assert stats["frame_update_ms"]["errors"] == 0
        assert view.participant.alpha == 0.25
        arrow = view.experimenter.arrows["a_user"]
        assert arrow.visible
        start = np.asarray(arrow.position)  # the arrow's node stands at the TCP
        assert np.linalg.norm(start - robot.twin.tcp_position()) < 0.05  # it moves on meanwhile
        messages = browser_state(view.participant_port)
        assert not [m for m in messages if m.get("name", "").startswith("/overlay")]
        view.show_alpha = False
        time.sleep(0.2)
        assert 'data-visible="false"' in view.participant.monitor_content
    finally:
        view.stop()
        loop.request_stop()
        runner.join(3.0)
        robot.disconnect()
    assert not view.publisher.running


def fake_sample(alpha: float) -> SimpleNamespace:
    v = np.array([0.05, 0.0, 0.0])
    return SimpleNamespace(
        alpha=alpha,
        p_tcp=np.array([0.64, 0.0, 0.4]),
        a_user=v,
        a_robot=-v,
        a_out=0.0 * v,
        goal_posterior=(),  # goal inference off, as a Sample has it
    )


def test_the_frame_source_repeats_its_frame_until_something_changes() -> None:
    robot = TwinRobot()
    robot.connect()
    try:
        twin = robot.twin
        loop = SimpleNamespace(latest=None, p_goal=np.array([0.79, 0.1, 0.1]))
        source = TwinFrameSource(twin, loop)
        assert source() is not source()  # no sample yet: always fresh
        loop.latest = fake_sample(0.4)
        first = source()
        assert source() is first and first.alpha == 0.4
        loop.latest = fake_sample(0.4)
        second = source()
        assert second is not first
        source.show_alpha = lambda: False
        hidden = source()
        assert hidden is not second and not hidden.show_alpha
        assert source() is hidden
        twin.reset("golf_ball", "near")
        assert source().model is twin.model
    finally:
        robot.disconnect()
