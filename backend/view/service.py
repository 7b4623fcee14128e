"""The running 3D views, as ``backend.runtime`` starts them: :data:`ViewService`.

:data:`ViewService` is :class:`backend.view.process.ViewProcess`: both displays
and their publisher in a process of their own, fed through shared memory from
the control loop's tick listener (``ViewService.start(service, settings)``,
``participant_port``, ``experimenter_port``, ``stats()``, ``stop()``). Stop it
before the control service.

:class:`InProcessViewService` is the same views on threads of the server
process, fed by :class:`SceneFrameSource` reading the robot's scene and the loop's
``latest`` sample:
simpler, but each frame's ~2 ms of Python then competes with the control loop
for the GIL (see ``backend.view.bench``). It is kept for comparison and for
tools that have no control loop to hook into.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any

from backend.view.displays import DEFAULT_HOST, ExperimenterDisplay, ParticipantDisplay
from backend.view.frame import ViewFrame, frame_from_scene
from backend.view.process import (  # one definition of each
    SceneSource,
    ViewProcess,
    ViewStartError,
    _Loop,
    _Service,
    _ViewSettings,
)
from backend.view.publisher import ViewPublisher
from sim import scene as sim_scene

__all__ = [
    "InProcessViewService",
    "SceneFrameSource",
    "TwinFrameSource",
    "ViewService",
    "ViewStartError",
]

log = logging.getLogger(__name__)


class SceneFrameSource:
    """``get_frame`` for the publisher: the robot's scene with the loop's newest sample.

    ``robot`` is anything with ``read_scene`` (a ``Robot``, or a ``sim.twin.Twin``);
    the model is its task's (``sim.scene.build_model``, cached: the twin's own).
    Returns the same frame again while neither the sample, the goal nor the task
    changed, so the publisher skips it. ``show_alpha`` is read at each frame (a
    bool, or a callable for a policy such as "hidden in the perception test").
    Runs on the publisher's thread: the twin's poses may then be up to one
    physics step apart, which no one can see.
    """

    def __init__(
        self, robot: SceneSource, loop: _Loop, show_alpha: bool | Callable[[], bool] = True
    ) -> None:
        self.robot = robot
        self.loop = loop
        self.show_alpha = show_alpha
        self._key: tuple[Any, ...] = ()  # (sample, goal, show, task) of the frame below
        self._frame: ViewFrame | None = None

    def __call__(self) -> ViewFrame:
        sample = self.loop.latest
        goal = self.loop.p_goal
        show = bool(self.show_alpha() if callable(self.show_alpha) else self.show_alpha)
        scene = self.robot.read_scene()
        frame, key = self._frame, self._key
        # By identity: the loop replaces its sample each tick and its goal per trial.
        same = (
            frame is not None
            and sample is not None
            and key[0] is sample
            and key[1] is goal
            and key[2] is show
            and key[3] == scene.task
        )
        if frame is None or not same:
            model = sim_scene.build_model(scene.task)
            frame = frame_from_scene(
                model, scene, sample, goal, show, getattr(self.loop, "goal_candidates", None)
            )
            self._frame, self._key = frame, (sample, goal, show, scene.task)
        return frame


#: The former name of :class:`SceneFrameSource`.
TwinFrameSource = SceneFrameSource


class InProcessViewService:
    """The participant display, the experimenter view and the publisher, on threads here."""

    def __init__(
        self,
        participant: ParticipantDisplay,
        experimenter: ExperimenterDisplay,
        publisher: ViewPublisher,
        source: SceneFrameSource,
    ) -> None:
        self.participant = participant
        self.experimenter = experimenter
        self.publisher = publisher
        self.source = source

    @classmethod
    def start(
        cls,
        service: _Service,
        settings: _ViewSettings,
        *,
        host: str = DEFAULT_HOST,
        show_alpha: bool | Callable[[], bool] = True,
    ) -> InProcessViewService:
        """Build both displays for ``service``'s robot and start publishing at the set rate."""
        model = sim_scene.build_model(service.robot.read_scene().task)
        participant = ParticipantDisplay(model, host=host, port=settings.viser_port)
        try:
            experimenter = ExperimenterDisplay(
                model, host=host, port=settings.viser_experimenter_port
            )
        except BaseException:
            participant.stop()
            raise
        source = SceneFrameSource(service.robot, service.loop, show_alpha)
        publisher = ViewPublisher(
            source, (participant, experimenter), rate_hz=settings.view_rate_hz
        )
        publisher.start()
        return cls(participant, experimenter, publisher, source)

    @property
    def participant_port(self) -> int:
        """The participant display's port, as taken."""
        return self.participant.port

    @property
    def experimenter_port(self) -> int:
        """The experimenter view's port, as taken (for the panel's iframe)."""
        return self.experimenter.port

    @property
    def show_alpha(self) -> bool | Callable[[], bool]:
        """Whether (or a callable saying whether) the participant sees alpha."""
        return self.source.show_alpha

    @show_alpha.setter
    def show_alpha(self, show: bool | Callable[[], bool]) -> None:
        self.source.show_alpha = show

    def stats(self) -> dict[str, Any]:
        """Ports and frame update figures (JSON-ready; NaN as None)."""
        figures = self.publisher.frame_update_ms()
        return {
            "participant_port": self.participant_port,
            "experimenter_port": self.experimenter_port,
            "rate_hz": self.publisher.rate_hz,
            "publishing": self.publisher.running,
            "frame_update_ms": {
                k: (None if isinstance(v, float) and math.isnan(v) else v)
                for k, v in figures.items()
            },
        }

    def stop(self) -> None:
        """Stop the publisher, then both servers."""
        try:
            self.publisher.stop()
        finally:
            self.participant.stop()
            self.experimenter.stop()


#: What ``backend.runtime`` starts: the views in their own process.
ViewService = ViewProcess
