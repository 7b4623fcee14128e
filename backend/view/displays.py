"""The two live 3D displays, each its own ``viser.ViserServer`` (own port, own thread).

- :class:`ParticipantDisplay` (default port 8080): the twin and the assistance
  level alpha as a progress bar with its percentage ("participants see the
  current level of assistance as a progress bar and a percentage"), drawn across
  the foot of the display in large type for a monitor across the table, which the
  perception test hides (:attr:`ParticipantDisplay.show_alpha`). Nothing else: none
  of viser's own interface shows.
- :class:`ExperimenterDisplay` (default port 8081, for an iframe in the
  experimenter's panel): the same twin plus overlays that never reach the
  participant's browser, being on another server: arrows from the TCP for
  a_user (blue), a_robot (green) and a_out (orange), 1 m long per m/s, and a
  goal marker at p_goal.

viser takes the next free port when the asked one is busy (and any free one for
port 0): :attr:`Display.port` is the one actually taken. Both are fed by
:class:`backend.view.publisher.ViewPublisher` through :meth:`Display.apply`,
which sends one frame as one ``atomic()`` batch, and nothing at all when
nothing changed.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import viser

from backend.view.frame import ViewFrame
from backend.view.scene import MujocoScene, PoseWriter

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

DEFAULT_HOST = "127.0.0.1"
PARTICIPANT_PORT = 8080
EXPERIMENTER_PORT = 8081

#: Arrow length per speed (m per m/s, i.e. s): 0.1 m/s draws a 10 cm arrow.
ARROW_SCALE_S = 1.0
#: Speeds below this (m/s) hide their arrow.
ARROW_MIN_SPEED_M_S = 1e-6
#: Arrow colours (RGB 0..255).
USER_RGB = (30, 100, 255)  # blue
ROBOT_RGB = (30, 170, 60)  # green
OUT_RGB = (255, 140, 0)  # orange
GOAL_RGB = (220, 40, 200)  # magenta
CANDIDATE_RGB = (150, 150, 150)  # grey: goal inference's candidate goals
_POINT_TOL_M = 1e-4  # arrows and the goal marker are re-sent when they moved more than this
_ARROW_QUAT_TOL = 1e-4  # ... or turned more than this (quaternion component)
_ARROW_LENGTH_TOL_M = 1e-3  # an arrow's length is re-sent when it changed more than this


@dataclass(frozen=True)
class CameraView:
    """A camera in the base frame: eye ``position``, ``look_at`` (m), ``up``, ``fov_deg``."""

    position: tuple[float, float, float]
    look_at: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov_deg: float = 50.0


#: From behind and above the participant's seat (the participant sits behind the base
#: looking along +x), a little to the left so that the wrist hides less of the gripper
#: and the objects (x 0.6-0.85 m): joystick forward is still "into the screen".
PARTICIPANT_CAMERA = CameraView(position=(-0.55, 0.30, 1.25), look_at=(0.70, 0.0, 0.05))
#: From the participant's right, close to the TCP's workspace, so the arrows read in 3D.
EXPERIMENTER_CAMERA = CameraView(position=(0.15, -0.80, 0.70), look_at=(0.68, 0.0, 0.22))


def add_command_arrows(scene: viser.SceneApi, prefix: str) -> dict[str, viser.ArrowsHandle]:
    """The ``a_user``, ``a_robot`` and ``a_out`` arrows under ``prefix``, hidden until drawn."""
    return {
        name: scene.add_arrows(
            f"{prefix}/{name}",
            points=np.zeros((1, 2, 3), dtype=np.float32),
            colors=rgb,
            shaft_radius=radius,
            head_radius=2.5 * radius,
            head_length=0.025,
            visible=False,
        )
        for name, rgb, radius in (
            ("a_user", USER_RGB, 0.005),
            ("a_robot", ROBOT_RGB, 0.005),
            ("a_out", OUT_RGB, 0.007),  # thicker: it shows where user and robot agree
        )
    }


def alpha_percent(alpha: float) -> float | None:
    """``alpha`` in [0, 1] as a progress-bar value in [0, 100] (clamped); None when NaN."""
    a = float(alpha)
    if math.isnan(a):
        return None
    return min(100.0, max(0.0, a * 100.0))


def _vectors_differ(a: FloatArray, b: FloatArray, tol: float) -> bool:
    # "not <=" so that NaN (never sent) counts as different.
    return not bool((np.abs(a - b) <= tol).all())


class Display:
    """A ``viser.ViserServer`` showing the twin; the base of both displays.

    ``host``/``port`` as for viser (port 0: any free port); ``label`` is shown at the
    top of the GUI panel; ``model`` the MuJoCo model to draw first.
    """

    def __init__(
        self,
        model: object,
        *,
        host: str,
        port: int,
        label: str,
        camera: CameraView,
        fast_poses: bool = True,
    ) -> None:
        self.label = label
        self.requested_port = port
        self.server = viser.ViserServer(host=host, port=port, label=label, verbose=False)
        self.port = int(self.server.get_port())
        self.host = host
        if port not in (0, self.port):
            log.warning("%s: port %d was busy, took %d instead", label, port, self.port)
        log.info("%s: 3D view at http://%s:%d", label, host, self.port)
        self._stopped = False
        try:
            self.server.gui.configure_theme(show_logo=False, show_share_button=False)
            self.set_camera(camera)
            self.scene = MujocoScene(self.server, model, fast_poses=fast_poses)
            with self.server.atomic():
                self._build()
        except BaseException:
            self.stop()  # no server thread outlives a failed construction
            raise

    @property
    def url(self) -> str:
        """The page's address (http)."""
        return f"http://{self.host}:{self.port}"

    def set_camera(self, camera: CameraView) -> None:
        """Set the view new clients start from (and "Reset View" returns to)."""
        initial = self.server.initial_camera
        initial.position = camera.position
        initial.look_at = camera.look_at
        initial.up = camera.up
        initial.fov = math.radians(camera.fov_deg)

    def apply(self, frame: ViewFrame) -> bool:
        """Show ``frame``: one ``atomic()`` batch, or nothing when nothing changed.

        Returns whether anything was sent. Call from one thread (the publisher's).
        """
        scene = self.scene
        if frame.model is not scene.model:
            scene.rebuild(frame.model)
        bodies = scene.changed_bodies(frame.xpos, frame.xquat)
        extras = self._pending(frame)
        if not bodies.size and not extras:
            return False
        with self.server.atomic():
            if bodies.size:
                scene.write_poses(bodies)
            if extras:
                self._send(frame)
        # Send the batch now: viser otherwise holds messages for up to one 1/60 s window,
        # which the participant would see as that much more latency on every frame.
        self.server.flush()
        return True

    def _build(self) -> None:
        """Add the display's own elements (GUI, overlays); called once, in ``__init__``."""

    def _pending(self, frame: ViewFrame) -> bool:
        """Whether the display's own elements (GUI, overlays) need an update for ``frame``."""
        return False

    def _send(self, frame: ViewFrame) -> None:
        """Update the display's own elements for ``frame`` (inside ``atomic()``)."""

    def stop(self) -> None:
        """Stop the server (idempotent); clients see it disconnect."""
        if self._stopped:
            return
        self._stopped = True
        self.server.stop()

    def __enter__(self) -> Display:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


#: The participant's monitor, drawn over viser's canvas by one HTML element of viser's
#: GUI (``gui.add_html``: its content is set as the element's inner HTML, so a
#: ``<style>`` in it applies to the whole page). viser's own interface (the control
#: panel, its title, notifications) is made invisible, the canvas stays; the bar spans
#: the display's width at its foot and the percentage is in large type (at least
#: 56 px, white on black). Below 900 px the bar takes a row of its own, under the
#: label and the number. The full-screen button is hidden while the page is full
#: screen. ``visibility`` rather than ``display``: a child may be visible inside a
#: hidden parent, so the overlay shows while the panel that holds it does not.
MONITOR_CSS = """<style>
body * { visibility: hidden !important; }
canvas, .soalab-monitor, .soalab-monitor *, .soalab-fullscreen { visibility: visible !important; }
.soalab-monitor { position: fixed; left: 0; right: 0; bottom: 0; z-index: 10000;
  display: flex; align-items: center; gap: max(16px, 2vw); box-sizing: border-box;
  padding: max(10px, 1.5vh) max(16px, 2vw); background: #000; color: #fff;
  font-family: system-ui, sans-serif; font-weight: 700; line-height: 1; }
.soalab-monitor[data-visible="false"] { visibility: hidden !important; }
.soalab-label { font-size: max(28px, 4vh); }
.soalab-bar { flex: 1; height: max(40px, 7vh); background: #333; border: 3px solid #fff;
  box-sizing: border-box; }
.soalab-fill { height: 100%; background: #ffd600; }
.soalab-percent { font-size: max(56px, 10vh); min-width: 4.2ch; margin-left: auto;
  text-align: right; font-variant-numeric: tabular-nums; }
@media (max-width: 900px) {
  .soalab-monitor { flex-wrap: wrap; row-gap: 8px; }
  .soalab-bar { order: 3; flex-basis: 100%; }
}
.soalab-fullscreen { position: fixed; top: 12px; right: 12px; z-index: 10001;
  font: 600 18px system-ui, sans-serif; padding: 8px 14px; color: #fff; background: #000c;
  border: 2px solid #fff; border-radius: 6px; cursor: pointer; }
:root:fullscreen .soalab-fullscreen { display: none; }
</style>"""

#: Puts the page full screen (a click is the user gesture the browser asks for).
_FULLSCREEN_BUTTON = (
    '<button class="soalab-fullscreen" data-testid="fullscreen" '
    'onclick="document.documentElement.requestFullscreen()">Full screen</button>'
)


def monitor_html(percent: float | None, *, visible: bool) -> str:
    """The participant monitor's HTML for bar value ``percent`` (0..100, None: a dash).

    With ``visible`` False (the perception test) the page gets no value at all: an
    empty, invisible monitor, and viser's interface stays hidden.
    """
    if not visible:
        body = '<div class="soalab-monitor" data-testid="alpha-monitor" data-visible="false"></div>'
        return MONITOR_CSS + _FULLSCREEN_BUTTON + body
    text = "–" if percent is None else f"{percent:.0f} %"
    width = 0.0 if percent is None else percent
    value = "" if percent is None else f' data-percent="{percent:.0f}"'
    body = (
        f'<div class="soalab-monitor" data-testid="alpha-monitor" data-visible="true"{value}>'
        '<span class="soalab-label">Assistance</span>'
        '<div class="soalab-bar" data-testid="alpha-bar">'
        f'<div class="soalab-fill" data-testid="alpha-fill" style="width: {width:.0f}%"></div>'
        "</div>"
        f'<span class="soalab-percent" data-testid="alpha-percent">{text}</span>'
        "</div>"
    )
    return MONITOR_CSS + _FULLSCREEN_BUTTON + body


class ParticipantDisplay(Display):
    """The participant's screen: the twin and the assistance level (bar + percentage).

    The bar and the percentage are one overlay across the foot of the display
    (:func:`monitor_html`); nothing of viser's own interface shows. Bar and number
    move in whole percents (the number's precision), so a dial turned slowly sends
    at most 101 different contents. Thread-safe for :attr:`show_alpha` and
    :meth:`set_alpha`; frames come from the publisher's thread.
    """

    def __init__(
        self,
        model: object,
        *,
        host: str = DEFAULT_HOST,
        port: int = PARTICIPANT_PORT,
        label: str = "SoA Lab",
        camera: CameraView = PARTICIPANT_CAMERA,
        show_alpha: bool = True,
        fast_poses: bool = True,
    ) -> None:
        self._lock = threading.Lock()
        self._show_alpha = bool(show_alpha)
        self._alpha = math.nan
        self._shown_html = self._target_locked()
        super().__init__(
            model, host=host, port=port, label=label, camera=camera, fast_poses=fast_poses
        )

    def _build(self) -> None:
        self.monitor = self.server.gui.add_html(self._shown_html)

    @property
    def alpha(self) -> float:
        """The alpha last given (NaN before any)."""
        return self._alpha

    @property
    def monitor_content(self) -> str:
        """The monitor's HTML as the browsers have it."""
        return self._shown_html

    @property
    def show_alpha(self) -> bool:
        """Whether the participant sees the assistance level (False in the perception test).

        While a publisher runs, each frame's ``show_alpha`` sets it.
        """
        return self._show_alpha

    @show_alpha.setter
    def show_alpha(self, show: bool) -> None:
        with self._lock:
            self._show_alpha = bool(show)
            self._refresh_locked()

    def set_alpha(self, alpha: float) -> None:
        """Show assistance level ``alpha`` in [0, 1] (clamped; NaN shows a dash)."""
        with self._lock:
            self._alpha = float(alpha)
            self._refresh_locked()

    def _target_locked(self) -> str:
        """The monitor's HTML the browser should have; while hidden, without any alpha."""
        if not self._show_alpha:
            return monitor_html(None, visible=False)
        percent = alpha_percent(self._alpha)
        return monitor_html(None if percent is None else round(percent), visible=True)

    def _refresh_locked(self) -> None:
        target = self._target_locked()
        if target == self._shown_html:
            return
        self.monitor.content = target
        self._shown_html = target

    def _pending(self, frame: ViewFrame) -> bool:
        with self._lock:
            self._alpha = float(frame.alpha)
            self._show_alpha = bool(frame.show_alpha)
            return self._target_locked() != self._shown_html

    def _send(self, frame: ViewFrame) -> None:
        with self._lock:
            self._refresh_locked()


class ExperimenterDisplay(Display):
    """The experimenter's view: the twin plus the command arrows and the goal marker.

    ``arrow_scale_s`` is the arrow length per speed (m per m/s).
    """

    def __init__(
        self,
        model: object,
        *,
        host: str = DEFAULT_HOST,
        port: int = EXPERIMENTER_PORT,
        label: str = "SoA Lab: experimenter view",
        camera: CameraView = EXPERIMENTER_CAMERA,
        arrow_scale_s: float = ARROW_SCALE_S,
        fast_poses: bool = True,
    ) -> None:
        if not arrow_scale_s > 0:
            raise ValueError(f"arrow_scale_s must be positive, got {arrow_scale_s!r}")
        self.arrow_scale_s = float(arrow_scale_s)
        self._arrow_state = {name: _Arrow() for name in ("a_user", "a_robot", "a_out")}
        self._dirty: list[str] = []
        self._goal_sent = np.full(3, np.nan)
        self._goal_dirty = False
        self._alpha_label = "alpha: –"
        self._alpha_dirty = False
        self._belief_label = ""
        self._belief_dirty = False
        self._candidates_sent = np.full((3, 3), np.nan)
        super().__init__(
            model, host=host, port=port, label=label, camera=camera, fast_poses=fast_poses
        )

    def _build(self) -> None:
        s = self.server.scene
        # Each arrow is drawn along its node's +x, length L: the node stands at the TCP,
        # turned towards the vector, so that most frames only move and turn it (the
        # cheap pose messages) and its geometry is re-sent only when L changes.
        self._writer = PoseWriter(s, fast=self.scene.fast_poses)
        self.arrows = add_command_arrows(s, "/overlay")
        self.goal_marker = s.add_icosphere(
            "/overlay/p_goal",
            radius=0.008,
            color=GOAL_RGB,
            opacity=0.75,
            cast_shadow=False,
            visible=False,
        )
        # Goal inference's candidates (never on the participant's display).
        self.candidate_markers = [
            s.add_icosphere(
                f"/overlay/goal_candidate_{i + 1}",
                radius=0.012,
                color=CANDIDATE_RGB,
                opacity=0.35,
                cast_shadow=False,
                visible=False,
            )
            for i in range(3)
        ]
        gui = self.server.gui
        gui.add_markdown(
            f"**Arrows from the TCP** ({self.arrow_scale_s:g} m per m/s): blue a_user, "
            "green a_robot, orange a_out. Magenta sphere: p_goal. Grey spheres: goal "
            "inference's candidates."
        )
        self.alpha_text = gui.add_markdown(self._alpha_label)
        self.belief_text = gui.add_markdown(self._belief_label)

    def _pending(self, frame: ViewFrame) -> bool:
        dirty = self._dirty
        dirty.clear()
        p_tcp = frame.p_tcp.tolist()
        for name, v in (
            ("a_user", frame.a_user),
            ("a_robot", frame.a_robot),
            ("a_out", frame.a_out),
        ):
            if self._arrow_state[name].target(p_tcp, v.tolist(), self.arrow_scale_s):
                dirty.append(name)
        goal = frame.p_goal
        finite = bool(np.isfinite(goal).all())
        self._goal_dirty = finite != self.goal_marker.visible or (
            finite and _vectors_differ(goal, self._goal_sent, _POINT_TOL_M)
        )
        a = frame.alpha
        label = "alpha: –" if math.isnan(a) else f"alpha: **{a:.2f}**"
        self._alpha_dirty = label != self._alpha_label
        self._alpha_label = label
        belief = belief_label(frame.goal_posterior)
        self._belief_dirty = belief != self._belief_label or not np.array_equal(
            frame.goal_candidates, self._candidates_sent, equal_nan=True
        )
        self._belief_label = belief
        return bool(dirty) or self._goal_dirty or self._alpha_dirty or self._belief_dirty

    def _send(self, frame: ViewFrame) -> None:
        for name in self._dirty:
            self._arrow_state[name].send(self.arrows[name], self._writer)
        if self._goal_dirty:
            goal = frame.p_goal
            finite = bool(np.isfinite(goal).all())
            if finite and _vectors_differ(goal, self._goal_sent, _POINT_TOL_M):
                self.goal_marker.position = goal
                self._goal_sent[:] = goal
            if self.goal_marker.visible != finite:
                self.goal_marker.visible = finite
        if self._alpha_dirty:
            self.alpha_text.content = self._alpha_label
        if self._belief_dirty:
            self.belief_text.content = self._belief_label
            for marker, point in zip(self.candidate_markers, frame.goal_candidates, strict=True):
                finite = bool(np.isfinite(point).all())
                if finite:
                    marker.position = point
                if marker.visible != finite:
                    marker.visible = finite
            self._candidates_sent[...] = frame.goal_candidates


def belief_label(posterior: FloatArray) -> str:
    """Goal inference's posterior as the experimenter's view prints it ("" when off)."""
    values = [float(p) for p in posterior if math.isfinite(p)]
    if not values:
        return ""
    best = max(range(len(values)), key=values.__getitem__)
    cells = [
        f"{i + 1}: **{p:.2f}**" if i == best else f"{i + 1}: {p:.2f}" for i, p in enumerate(values)
    ]
    return "goal posterior: " + " · ".join(cells)


_NAN3 = (math.nan, math.nan, math.nan)
_NAN4 = (math.nan, math.nan, math.nan, math.nan)


def _differ(a: tuple[float, ...], b: tuple[float, ...], tol: float) -> bool:
    # "not <=" so that NaN (never sent) counts as different.
    return any(not abs(x - y) <= tol for x, y in zip(a, b, strict=True))


class _Arrow:
    """One overlay arrow: where it should be (from the frame) and what was sent.

    The arrow is drawn from its node's origin along its +x, ``length`` m long; the
    node is placed at the TCP and turned so that +x points along the vector.
    """

    def __init__(self) -> None:
        self.visible = False
        self.position: tuple[float, ...] = _NAN3
        self.wxyz: tuple[float, ...] = _NAN4
        self.length = math.nan
        self.sent_visible = False
        self.sent_position: tuple[float, ...] = _NAN3
        self.sent_wxyz: tuple[float, ...] = _NAN4
        self.sent_length = math.nan

    def target(self, p_tcp: list[float], v: list[float], scale_s: float) -> bool:
        """Set the target for TCP ``p_tcp`` (m) and vector ``v`` (m/s); True if it changed."""
        vx, vy, vz = v
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        self.visible = math.isfinite(speed) and speed >= ARROW_MIN_SPEED_M_S
        self.visible = self.visible and all(math.isfinite(c) for c in p_tcp)
        if self.visible:
            ux, uy, uz = vx / speed, vy / speed, vz / speed
            # The shortest rotation taking +x to u: (1 + ux, x cross u), normalized.
            w = 1.0 + ux
            if w < 1e-9:  # u = -x: half a turn about z
                self.wxyz = (0.0, 0.0, 0.0, 1.0)
            else:
                n = math.sqrt(w * w + uy * uy + uz * uz)
                self.wxyz = (w / n, 0.0, -uz / n, uy / n)
            self.position = tuple(p_tcp)
            self.length = speed * scale_s
        return self.visible != self.sent_visible or (
            self.visible
            and (
                _differ(self.position, self.sent_position, _POINT_TOL_M)
                or _differ(self.wxyz, self.sent_wxyz, _ARROW_QUAT_TOL)
                or not abs(self.length - self.sent_length) <= _ARROW_LENGTH_TOL_M
            )
        )

    def send(self, handle: viser.ArrowsHandle, writer: PoseWriter) -> None:
        """Send what changed of the target to ``handle`` (inside ``atomic()``)."""
        if self.visible:
            if _differ(self.position, self.sent_position, _POINT_TOL_M):
                writer.position(handle, self.position)
                self.sent_position = self.position
            if _differ(self.wxyz, self.sent_wxyz, _ARROW_QUAT_TOL):
                writer.orientation(handle, self.wxyz)
                self.sent_wxyz = self.wxyz
            if not abs(self.length - self.sent_length) <= _ARROW_LENGTH_TOL_M:
                points = np.zeros((1, 2, 3), dtype=np.float32)
                points[0, 1, 0] = self.length
                handle.points = points
                self.sent_length = self.length
        if self.visible != self.sent_visible:
            handle.visible = self.visible
            self.sent_visible = self.visible
