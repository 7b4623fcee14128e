"""The replay page: recorded trials in the experimenter's 3D view, with their time plots.

One ``viser.ViserServer`` (default port 8082, beside the live views' 8080 and
8081) shows one trial, or two side by side (a perception pair: the first on the
left, the second :data:`PANE_OFFSET_M` to its right, each labelled). Each pane
is the twin's scene posed from the recording (:class:`~backend.replay.pose.
RecordedPose`: the recorded joint angles, ``qpos`` then ``mj_forward``), the
command arrows of the live experimenter's view (blue a_user, green a_robot,
orange a_out, from the TCP, 1 m per m/s) and the goal marker; the GUI panel has
the controls (play/pause, the time slider to scrub, the speed), and per trial
its alpha bar and a plot of theta_d (deg, left axis) and alpha (right axis)
over the trial, the part already played drawn solid and the rest faint.

:meth:`ReplayView.show` poses every pane at one replay time (what the player
thread does at :data:`FRAME_RATE_HZ` while playing, and what scrubbing does).
Time 0 is each trial's first sample; a shorter trial stays at its last sample.
"""

from __future__ import annotations

import itertools
import logging
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import numpy.typing as npt
import viser

from backend.replay.clock import SPEEDS, ReplayClock
from backend.replay.pose import RecordedPose
from backend.replay.recording import TrialRecording
from backend.view.displays import (
    ARROW_MIN_SPEED_M_S,
    ARROW_SCALE_S,
    EXPERIMENTER_CAMERA,
    GOAL_RGB,
    add_command_arrows,
    alpha_percent,
)
from backend.view.scene import MujocoScene
from sim import tasks

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

REPLAY_PORT: Final = 8082
#: Frames per second the player poses the panes at while playing.
FRAME_RATE_HZ: Final = 30.0
#: Plot updates per second while playing (the plot is re-sent whole).
PLOT_RATE_HZ: Final = 5.0
#: The second pane stands this far to the first's right (-y), m: the table is 1.2 m wide.
PANE_OFFSET_M: Final = 1.5
#: Points per plotted series (the samples are binned down to this).
PLOT_POINTS: Final = 400
_THETA_RGB = "#d0421b"
_ALPHA_RGB = "#1f6fd1"
_FAINT = "rgba(120,120,120,0.45)"


def _css(rgb: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


@dataclass
class _PlotData:
    """A trial's plot, binned: time (s from the first sample), theta_d (deg), alpha."""

    x: FloatArray
    theta_deg: FloatArray
    alpha: FloatArray

    @classmethod
    def of(cls, rec: TrialRecording, points: int = PLOT_POINTS) -> _PlotData:
        t = rec.t - rec.t_start
        theta = np.degrees(rec.theta_d)
        alpha = rec.alpha_used
        n = len(rec)
        if n <= points:
            return cls(t.copy(), theta, alpha.copy())
        edges = np.linspace(0, n, points + 1).astype(int)
        x = np.array([t[a] for a in edges[:-1]])
        with np.errstate(all="ignore"):
            th = np.array(
                [
                    np.nanmean(theta[a:b]) if np.isfinite(theta[a:b]).any() else math.nan
                    for a, b in itertools.pairwise(edges)
                ]
            )
        al = np.array([alpha[a] for a in edges[:-1]])
        return cls(x, th, al)


class _Pane:
    """One trial's scene, overlays and GUI."""

    def __init__(
        self,
        server: viser.ViserServer,
        rec: TrialRecording,
        k: int,
        offset: tuple[float, float, float],
    ) -> None:
        self.rec = rec
        self.pose = RecordedPose(rec)
        s = server.scene
        root = f"/replay{k}"
        self.frame = s.add_frame(root, show_axes=False, position=offset)
        self.scene = MujocoScene(server, self.pose.model, root=f"{root}/twin")
        side = ("left", "right")[k] if k < 2 else str(k + 1)
        s.add_label(
            f"{root}/label",
            f"trial {rec.trial_id}",
            position=(0.40, 0.0, 0.30),
        )
        self.arrows = add_command_arrows(s, f"{root}/overlay")
        try:
            goal = tasks.goal_position(rec.task, rec.goal)
            s.add_icosphere(
                f"{root}/overlay/p_goal",
                radius=0.008,
                color=GOAL_RGB,
                opacity=0.75,
                cast_shadow=False,
                position=tuple(goal.tolist()),
            )
        except ValueError:  # pragma: no cover - the pose already validated task and goal
            pass
        gui = server.gui
        self.folder = gui.add_folder(f"Trial {rec.trial_id} ({side})")
        with self.folder:
            notes = [rec.label(), f"source: {rec.source}", self.pose.object_note]
            if rec.missing:
                notes.append("not in these samples: " + ", ".join(rec.missing))
            gui.add_markdown("  \n".join(notes))
            self.alpha_text = gui.add_markdown("α: –")
            self.alpha_bar = gui.add_progress_bar(0.0, color="blue")
            self.state_text = gui.add_markdown("")
            self.plot_data = _PlotData.of(rec)
            self.plot = gui.add_uplot(
                data=self._series(-1.0),
                series=(
                    {"label": "t (s)"},
                    {"label": "θd (deg)", "stroke": _FAINT, "scale": "deg", "width": 1},
                    {"label": "α", "stroke": _FAINT, "scale": "alpha", "width": 1},
                    {"label": "θd played", "stroke": _THETA_RGB, "scale": "deg", "width": 2},
                    {"label": "α played", "stroke": _ALPHA_RGB, "scale": "alpha", "width": 2},
                ),
                scales={
                    "x": {"time": False},
                    "deg": {"auto": False, "range": (0.0, 180.0)},
                    "alpha": {"auto": False, "range": (0.0, 1.0)},
                },
                axes=(
                    {"label": "t (s)"},
                    {"scale": "deg", "label": "θd (deg)", "stroke": _THETA_RGB},
                    {"scale": "alpha", "label": "α", "side": 1, "stroke": _ALPHA_RGB},
                ),
                title=f"trial {rec.trial_id}: θd and α",
                aspect=1.6,
            )
        self.index = -1
        self.plot_t = math.nan

    def _series(self, t: float) -> tuple[FloatArray, ...]:
        p = self.plot_data
        played = p.x <= t
        return (
            p.x,
            p.theta_deg,
            p.alpha,
            np.where(played, p.theta_deg, np.nan),
            np.where(played, p.alpha, np.nan),
        )

    def show(self, t: float, *, plot: bool) -> int:
        """Pose the pane at replay time ``t`` (s from the trial's first sample)."""
        rec = self.rec
        i = self.pose.show_time(rec.t_start + t)
        if i != self.index:
            d = self.pose.data
            self.scene.update_poses(d.xpos, d.xquat)
            p = rec.p_tcp[i]
            for name, vecs in (
                ("a_user", rec.a_user),
                ("a_robot", rec.a_robot),
                ("a_out", rec.a_out),
            ):
                v = vecs[i]
                speed = float(np.linalg.norm(v))
                handle = self.arrows[name]
                visible = math.isfinite(speed) and speed >= ARROW_MIN_SPEED_M_S
                if visible:
                    pts = np.array([[p, p + v * ARROW_SCALE_S]], dtype=np.float32)
                    handle.points = pts
                if handle.visible != visible:
                    handle.visible = visible
            a = float(rec.alpha_used[i])
            percent = alpha_percent(a)
            self.alpha_bar.value = 0.0 if percent is None else percent  # type: ignore[misc]  # (viser's typing)
            text = "α: –" if percent is None else f"α: **{a:.2f}**"
            if abs(float(rec.alpha[i]) - a) > 1e-9 and math.isfinite(float(rec.alpha[i])):
                text += f" (requested {float(rec.alpha[i]):.2f}, capped)"
            self.alpha_text.content = text
            theta = float(rec.theta_d[i])
            th = "–" if not math.isfinite(theta) else f"{math.degrees(theta):.1f}°"
            phase = rec.grasp_phase[i] or "–"
            pre = " (before the start)" if bool(rec.before_start[i]) else ""
            self.state_text.content = (
                f"t = {rec.t[i] - rec.t_start:.3f} s · tick {int(rec.tick[i])}{pre} · "
                f"θd {th} · grasp {phase}"
            )
            self.index = i
        if plot and t != self.plot_t:
            self.plot.data = self._series(t)
            self.plot_t = t
        return i


class ReplayView:
    """The replay page for ``recordings`` (one, or two side by side), on ``host:port``."""

    def __init__(
        self,
        recordings: Sequence[TrialRecording],
        *,
        host: str = "127.0.0.1",
        port: int = REPLAY_PORT,
    ) -> None:
        if not recordings:
            raise ValueError("give at least one trial to replay")
        if len(recordings) > 2:
            raise ValueError(f"at most two trials side by side, got {len(recordings)}")
        self.recordings = tuple(recordings)
        self.clock = ReplayClock(max(r.duration_s for r in self.recordings))
        ids = " and ".join(str(r.trial_id) for r in self.recordings)
        self.server = viser.ViserServer(
            host=host, port=port, label=f"SoA Lab: replay of trial {ids}", verbose=False
        )
        self.host = host
        self.port = int(self.server.get_port())
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._setting_slider = False
        self._last_plot = -math.inf
        try:
            self._build()
        except BaseException:
            self.server.stop()
            raise

    @property
    def url(self) -> str:
        """The page's address."""
        return f"http://{self.host}:{self.port}"

    def _build(self) -> None:
        server = self.server
        server.gui.configure_theme(show_logo=False, show_share_button=False, control_width="large")
        n = len(self.recordings)
        cam = EXPERIMENTER_CAMERA
        # Two panes: look at the middle between them, from further back.
        shift = -PANE_OFFSET_M / 2 * (n - 1)
        initial = server.initial_camera
        back = 0.9 * (n - 1)
        initial.position = (
            cam.position[0] - back,
            cam.position[1] + shift - back,
            cam.position[2] + 0.5 * (n - 1),
        )
        initial.look_at = (cam.look_at[0], cam.look_at[1] + shift, cam.look_at[2])
        initial.up = cam.up
        initial.fov = math.radians(cam.fov_deg)
        gui = server.gui
        with server.atomic():
            gui.add_markdown(
                "**Replay** from the recorded samples: the arm at its recorded joint "
                f"angles. Arrows from the TCP ({ARROW_SCALE_S:g} m per m/s): blue a_user, "
                "green a_robot, orange a_out. Magenta sphere: p_goal."
            )
            self.play_button = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.time_slider = gui.add_slider(
                "time (s)",
                min=0.0,
                max=max(self.clock.duration_s, 1e-3),
                step=0.002,
                initial_value=0.0,
            )
            self.speed = gui.add_dropdown(
                "speed", options=tuple(f"{s:g}x" for s in SPEEDS), initial_value="1x"
            )
            self.panes = [
                _Pane(server, rec, k, (0.0, -PANE_OFFSET_M * k, 0.0))
                for k, rec in enumerate(self.recordings)
            ]
        self.play_button.on_click(lambda _: self.toggle())
        self.time_slider.on_update(self._on_slider)
        self.speed.on_update(lambda e: self.clock.set_speed(float(e.target.value.rstrip("x"))))
        self.show(0.0)

    def _on_slider(self, event: Any) -> None:
        if self._setting_slider:
            return
        self.seek(float(event.target.value))

    def _sync_controls(self, t: float) -> None:
        playing = self.clock.playing
        label = "Pause" if playing else "Play"
        if self.play_button.label != label:
            self.play_button.label = label
            self.play_button.icon = viser.Icon.PLAYER_PAUSE if playing else viser.Icon.PLAYER_PLAY
        self._setting_slider = True
        try:
            self.time_slider.value = round(t, 3)  # type: ignore[misc]  # (viser's typing)
        finally:
            self._setting_slider = False

    def show(self, t: float, *, plot: bool = True) -> list[int]:
        """Pose every pane at replay time ``t`` (s); the sample index shown in each."""
        with self._lock, self.server.atomic():
            shown = [pane.show(t, plot=plot) for pane in self.panes]
            self._sync_controls(t)
        return shown

    def seek(self, t: float) -> list[int]:
        """Scrub to replay time ``t`` (clamped to the trials' time line)."""
        return self.show(self.clock.seek(t))

    def play(self) -> None:
        """Start playing (and the player thread, once)."""
        self.clock.play()
        self._ensure_thread()

    def pause(self) -> None:
        """Pause where it is."""
        self.clock.pause()
        self.show(self.clock.t)

    def toggle(self) -> None:
        """Play or pause."""
        if self.clock.playing:
            self.pause()
        else:
            self.play()

    def _ensure_thread(self) -> None:
        if self._thread is None or not self._thread.is_alive():
            self._thread = threading.Thread(target=self._run, name="replay-player", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        period = 1.0 / FRAME_RATE_HZ
        while not self._stop.wait(period):
            playing = self.clock.playing
            t = self.clock.t
            now = time.monotonic()
            plot = not playing or now - self._last_plot >= 1.0 / PLOT_RATE_HZ
            if plot:
                self._last_plot = now
            self.show(t, plot=plot)
            if not playing:
                return  # paused, or at the end: play() starts the thread again

    def wait(self) -> None:
        """Block until :meth:`stop` (the command line's replay runs until interrupted)."""
        self._stop.wait()

    def stop(self) -> None:
        """Stop the player and the server (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.server.stop()

    def __enter__(self) -> ReplayView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
