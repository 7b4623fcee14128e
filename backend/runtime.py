"""The composition root: builds and starts every part of the running service, and stops it.

Order matters and is the same every time: data folder, database (migrated to
head, trials left running by a crash marked interrupted), writer thread,
robot and control loop, 3D views. Stopping runs it backwards: the running
trial is closed as interrupted, the arm stopped, buffers flushed.
"""

from __future__ import annotations

import logging
from collections.abc import Collection
from pathlib import Path
from typing import Any

from backend.config import Settings
from backend.control.loop import LoopConfig, RealTimeClock
from backend.control.service import ControlService
from backend.inputs.mappings import GamepadMappings
from backend.robots.base import Robot
from backend.robots.twin import TwinRobot
from backend.storage.store import DatabaseTrialStore
from backend.study.service import StudyService
from backend.study.store import StudyStore
from backend.view.service import ViewService

log = logging.getLogger(__name__)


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
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        self.store = DatabaseTrialStore.open(
            settings.resolved_database_url, commit_interval_s=settings.commit_interval_s
        )
        self.database_label = self.store.label
        self.mappings = GamepadMappings(settings.data_dir / "gamepad_mappings.json")
        robot = make_robot(settings)
        config = LoopConfig(
            rate_hz=robot.control_rate_hz,
            v_max=settings.v_max,
            input_timeout_s=settings.input_timeout_s,
        )
        self.service = ControlService(
            robot,
            self.store,
            config=config,
            # A rehearsal's ticks are shorter than the clock's final spin: sleep only.
            clock=RealTimeClock(speed=settings.rehearsal_speed, spin_s=0.0)
            if settings.rehearsal_speed > 1.0
            else RealTimeClock(),
            settings_snapshot=settings.model_dump(mode="json"),
            rehearsal=settings.rehearsal,
            cpu_wakeup_latency_us=settings.cpu_wakeup_latency_us,
        )
        self.study = StudyService(StudyStore(self.store.engine), self.service)
        cut = self.study.recover()
        if cut:
            log.warning("sessions %s resume with an interrupted trial to re-run", cut)
        self.view: ViewService | None = None
        self.viser_port: int | None = None
        self.viser_experimenter_port: int | None = None

    def start(self) -> Runtime:
        """Start the control loop and the 3D views."""
        self.service.start()
        try:
            self.view = ViewService.start(
                self.service,
                self.settings,
                host=self.settings.viser_host,
                show_alpha=lambda: self.service.alpha_shown,
                alpha_blind=lambda: self.service.blind,
            )
        except BaseException:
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

    def stop(self) -> None:
        """Close the running trial as interrupted, stop the arm, flush and close storage."""
        try:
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
        """The live state for the panel."""
        out = self.service.snapshot()
        if self.view is not None:
            out["view"] = self.view.stats()
        return out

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

        ``files`` writes only those files (see ``backend.storage.export.export_study``).
        """
        return self.store.export(out_dir, files=files)
