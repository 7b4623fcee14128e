"""The composition root: builds and starts every part of the running service, and stops it.

Order matters and is the same every time: data folder, database (migrated to
head, trials left running by a crash marked interrupted), writer thread,
robot and control loop, 3D views. Stopping runs it backwards: the running
trial is closed as interrupted, the arm stopped, buffers flushed.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Collection
from pathlib import Path
from typing import TYPE_CHECKING, Any

from backend.config import InputName, Settings
from backend.control.child import make_clock
from backend.control.loop import LoopConfig
from backend.control.process import ControlProcess, ViewProxy
from backend.control.service import ControlService, ServiceError
from backend.inputs.hub import InputHub
from backend.inputs.mappings import GamepadMappings
from backend.replay.process import ReplayProcess
from backend.robots.base import Robot
from backend.robots.twin import TwinRobot
from backend.storage.store import DatabaseTrialStore
from backend.study.service import StudyService
from backend.study.store import StudyStore
from backend.view.service import ViewService

if TYPE_CHECKING:
    from backend.inputs.server_devices import ServerDevices

log = logging.getLogger(__name__)

#: The hub client the server devices drive as (``server_devices.SERVER_CLIENT``, which
#: cannot be imported here without python-evdev).
SERVER_INPUT_CLIENT = "server devices"


class ServerInputUnavailableError(ValueError):
    """``--input server`` was asked for where python-evdev cannot run."""


def check_server_input() -> None:
    """Raise ``ServerInputUnavailableError`` unless python-evdev can be imported here."""
    try:
        import backend.inputs.server_devices  # noqa: F401, PLC0415
    except ImportError as exc:
        raise ServerInputUnavailableError(
            f"--input server reads the stick and dial with python-evdev, which runs on Linux "
            f"only and cannot be imported here ({exc}); use --input page (a browser tab)"
        ) from exc


def make_server_devices(
    settings: Settings, service: ControlService | ControlProcess, mappings: GamepadMappings
) -> ServerDevices:
    """The server's input devices feeding ``service``'s hub (not started yet).

    python-evdev is imported here only, so that a service reading a page's
    input starts on a machine without it (macOS, Windows).
    """
    check_server_input()
    from backend.inputs.server_devices import EVDEV_OS, ServerDevices  # noqa: PLC0415

    return ServerDevices(
        service.hub,
        service.clock.now,
        mapping_for=lambda key: mappings.get(key, EVDEV_OS),
        speed=settings.rehearsal_speed,
        dial_steps=settings.server_dial_steps,
    )


def make_robot(settings: Settings) -> Robot:
    """The configured robot driver, at the configured control rate (or its own).

    The Gen3 drivers are imported only when chosen (``gen3`` needs Kinova's package).
    """
    rate = settings.control_rate_hz
    if settings.robot == "twin":
        return TwinRobot() if rate is None else TwinRobot(control_rate_hz=rate)
    from backend.robots.gen3 import Gen3Config, Gen3Robot  # noqa: PLC0415

    config = Gen3Config(
        address=settings.robot_address,
        username=settings.robot_username,
        password=settings.robot_password.get_secret_value(),
        control_rate_hz=Gen3Config.control_rate_hz if rate is None else rate,
    )
    if settings.robot == "gen3-emulator":
        from backend.robots.kortex_emulator.robot import EmulatedGen3  # noqa: PLC0415

        return EmulatedGen3(config)
    return Gen3Robot(config)


class Runtime:
    """Everything the service runs, wired together (one per process)."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        if settings.input == "server":
            check_server_input()  # before anything opens: a clear error, nothing to undo
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        self.store = DatabaseTrialStore.open(
            settings.resolved_database_url, commit_interval_s=settings.commit_interval_s
        )
        self.database_label = self.store.label
        self.mappings = GamepadMappings(settings.data_dir / "gamepad_mappings.json")
        self.service: ControlService | ControlProcess
        if settings.control_process:
            # The loop, the robot and the 3D views in a process of their own (see
            # backend.control.process): nothing the web side does holds their GIL.
            self.service = ControlProcess(settings, self.store)
            self.hub: InputHub = self.service.hub
        else:
            robot = make_robot(settings)
            config = LoopConfig(
                rate_hz=robot.control_rate_hz,
                v_max=settings.v_max,
                input_timeout_s=settings.input_timeout_s,
            )
            clock = make_clock(settings)
            #: Where every participant input arrives (pages, server devices), on the loop's
            #: clock.
            self.hub = InputHub(clock.now)
            self.service = ControlService(
                robot,
                self.store,
                config=config,
                clock=clock,
                settings_snapshot=settings.model_dump(mode="json"),
                rehearsal=settings.rehearsal,
                cpu_wakeup_latency_us=settings.cpu_wakeup_latency_us,
                hub=self.hub,
            )
        #: Where the participant's input is read now (the panel may switch it).
        self.input: InputName = settings.input
        self._input_lock = threading.Lock()
        self.server_devices: ServerDevices | None = (
            make_server_devices(settings, self.service, self.mappings)
            if settings.input == "server"
            else None
        )
        self.study = StudyService(StudyStore(self.store.engine), self.service)
        cut = self.study.recover()
        if cut:
            log.warning("sessions %s resume with an interrupted trial to re-run", cut)
        self.view: ViewService | ViewProxy | None = None
        #: The replay the panel opened (``soalab replay`` in a child process), if any.
        self.replay = ReplayProcess(settings.resolved_database_url, settings.data_dir)
        self.viser_port: int | None = None
        self.viser_experimenter_port: int | None = None

    def start(self) -> Runtime:
        """Start the control loop and the 3D views."""
        self.service.start()
        if self.server_devices is not None:
            self.server_devices.start()
        if isinstance(self.service, ControlProcess):
            self.view = self.service.view
            self.service.add_restart_listener(self._control_restarted)
        else:
            try:
                self.view = ViewService.start(
                    self.service,
                    self.settings,
                    host=self.settings.viser_host,
                    show_alpha=lambda: self.service.alpha_shown,
                    alpha_blind=lambda: self.service.blind,
                )
            except BaseException:
                if self.server_devices is not None:
                    self.server_devices.stop()
                self.service.shutdown()
                self.store.close()
                raise
        self.viser_port = self.view.participant_port
        self.viser_experimenter_port = self.view.experimenter_port
        log.info(
            "SoA Lab running: robot %s at %.0f Hz, participant display on port %s, "
            "experimenter view on port %s, database %s",
            self.service.robot.name,
            self.service.loop.config.rate_hz,
            self.viser_port,
            self.viser_experimenter_port,
            self.database_label,
        )
        return self

    def _control_restarted(self) -> None:
        """A new control process took over: its 3D views may listen on other ports."""
        if self.view is not None:
            self.viser_port = self.view.participant_port
            self.viser_experimenter_port = self.view.experimenter_port

    def stop(self) -> None:
        """Close the running trial as interrupted, stop the arm, flush and close storage."""
        try:
            self.replay.stop()
            if self.server_devices is not None:
                self.server_devices.stop()
            if self.view is not None:
                self.view.stop()
        finally:
            try:
                self.service.shutdown()
            finally:
                lost = not self.store.close()
                log.log(
                    logging.ERROR if lost else logging.INFO,
                    "SoA Lab stopped%s",
                    ": some samples could not be stored (see above)" if lost else "",
                )

    def state(self) -> dict[str, Any]:
        """The live state for the panel, from memory only: it never waits.

        The WebSocket pushes it to every page from the event loop that also
        receives the joystick input, so it holds nothing that needs a round
        trip (the 3D view's figures are a pipe round trip to its process, up to
        ``STATS_TIMEOUT_S``: they are at ``/api/loop-stats``, served off the loop).
        """
        out = self.service.snapshot()
        out["input"] = self.input
        if self.server_devices is not None:
            out["server_devices"] = self.server_devices.status
        return out

    def set_input(self, name: InputName) -> None:
        """Read the participant's input from ``name`` from now on (the panel's choice).

        ``"server"`` starts the server devices, which take the driving lease
        (the experimenter chose them); ``"page"`` stops them and frees it.
        Refused (``ServiceError``) while a trial is armed or running, and
        (``ServerInputUnavailableError``) where python-evdev cannot run;
        either way nothing changes.
        """
        with self._input_lock:
            if name == self.input:
                return
            if self.service.current_trial_id is not None or self.service.armed_spec is not None:
                raise ServiceError("stop the trial first: the input changes between trials")
            if name == "server":
                devices = make_server_devices(self.settings, self.service, self.mappings)
                self.service.hub.claim(SERVER_INPUT_CLIENT, force=True)
                self.server_devices = devices.start()
            else:
                running, self.server_devices = self.server_devices, None
                if running is not None:
                    running.stop()
            self.input = name
            log.info("the participant's input is read from %s now", name)

    def analyze(self, out_dir: Path) -> dict[str, Any]:
        """The paper's analyses of the database (``backend.analysis``) into ``out_dir``.

        The trial-level files are exported to a temporary folder (no samples) and
        analysed; the results (results.json's object) are returned.
        """
        # Imported on first use: pandas, scipy and matplotlib take seconds to load.
        from backend.analysis.run import analyze_store  # noqa: PLC0415

        return analyze_store(self.store, out_dir)

    def export(self, out_dir: Path, files: Collection[str] | None = None) -> dict[str, int]:
        """Write every table as CSV with its codebook into ``out_dir``; row counts per file.

        ``files`` writes only those files (see ``backend.export.csv.export_study``).
        The writer is flushed, then the files are written by a process of their own
        (``backend.export.process``: the samples' reader must not share this process
        with the writer's SQLite connection).
        """
        from backend.export.process import export_in_child  # noqa: PLC0415

        self.store.flush()
        return export_in_child(self.settings.resolved_database_url, out_dir, files=files)
