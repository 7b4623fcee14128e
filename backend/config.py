"""One validated settings object for the whole service.

Values come from environment variables prefixed ``SOALAB_`` (for example
``SOALAB_DATABASE_URL``), then from command-line flags, which override them.
Bad values are refused when the service starts, with the variable named,
never in the middle of a session.
"""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

RobotName = Literal["twin", "gen3", "gen3-emulator"]
#: Where the participant's stick and dial are read: a browser page, or the service's own
#: computer (Linux, python-evdev).
InputName = Literal["page", "server"]


def is_loopback(host: str) -> bool:
    """Is ``host`` an address only this machine can reach?"""
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return host == "localhost"


class Settings(BaseSettings):
    """Everything the service can be told; the defaults run the twin on SQLite."""

    # An empty variable counts as unset: what docker compose passes for `${VAR:-}`.
    model_config = SettingsConfigDict(
        env_prefix="SOALAB_", extra="forbid", frozen=True, env_ignore_empty=True
    )

    host: str = Field("127.0.0.1", description="address the web service listens on")
    port: int = Field(8000, ge=0, le=65535, description="web service port (0: any free port)")
    data_dir: Path = Field(Path("data"), description="folder for the SQLite file and exports")
    database_url: str | None = Field(
        None,
        description="SQLAlchemy URL; default sqlite:///<data_dir>/soalab.db "
        "(PostgreSQL: postgresql+psycopg://user@host/db)",
    )
    robot: RobotName = Field(
        "twin",
        description="robot driver: the MuJoCo twin, a Kinova Gen3 over Kortex, or the Gen3 "
        "driver against the Kortex emulator",
    )
    robot_address: str = Field("192.168.1.10", description="the Gen3's IP address (gen3)")
    robot_username: str = Field("admin", description="the Gen3's user name (Kinova's default)")
    robot_password: SecretStr = Field(
        SecretStr("admin"), description="the Gen3's password (Kinova's default)"
    )
    input: InputName = Field(
        "page",
        description="where the participant's stick and dial are read: page (a browser tab's "
        "gamepad or keyboard) or server (devices plugged into this computer; Linux)",
    )
    server_dial_steps: int | None = Field(
        None,
        ge=1,
        le=100_000,
        description="with input server: a relative encoder's steps for alpha's full range "
        "(default: the encoder's own, PowerMate 100, ShuttleXpress 20)",
    )
    control_rate_hz: float | None = Field(
        None,
        gt=0,
        le=2000,
        description="control loop rate; default: the robot's own (twin 500, gen3 40)",
    )
    viser_host: str = Field(
        "127.0.0.1",
        description="loopback address the 3D views listen on; other computers open them "
        "through the service (/view/display/<token>/, /view/experimenter/)",
    )
    viser_port: int = Field(8080, ge=0, le=65535, description="participant display (viser)")
    viser_experimenter_port: int = Field(
        8081, ge=0, le=65535, description="experimenter 3D view with overlays (viser)"
    )
    view_rate_hz: float = Field(60.0, ge=1, le=60, description="3D view update rate (Hz)")
    input_timeout_s: float = Field(
        0.1, gt=0, le=1.0, description="input older than this stops the arm"
    )
    v_max: float = Field(0.1, gt=0, le=0.25, description="TCP speed limit (m/s)")
    commit_interval_s: float = Field(
        0.05, gt=0, le=0.1, description="writer commits at least this often"
    )
    ws_max_message_bytes: int = Field(4096, ge=256, le=1 << 20)
    ws_max_messages_per_s: float = Field(
        240.0,
        ge=60.0,
        le=10_000.0,
        description="messages a page may send per second on the input WebSocket (bursts of "
        "one second's worth); a faster page is disconnected and its input dropped",
    )
    max_request_body_bytes: int = Field(
        1 << 20,
        ge=1024,
        le=64 << 20,
        description="largest request body (bytes); larger ones get 413 before being read",
    )
    cpu_wakeup_latency_us: int = Field(
        0,
        ge=-1,
        le=100_000,
        description="while the loop runs, keep idle cores out of sleep states slower to "
        "leave than this (µs; 0: cores poll, the fastest ticks; -1: no request)",
    )
    experimenter_secret: SecretStr | None = Field(
        None,
        min_length=12,
        description="the panel's password when served on a non-loopback address "
        "(default: one is generated and printed at start)",
    )
    public_url: str | None = Field(
        None,
        description="the address tablets reach the service at, for the pairing QR code "
        "(default: the address the panel was opened at)",
    )
    control_process: bool = Field(
        False,
        description="run the control loop, the robot driver and the 3D views in a process of "
        "their own, apart from the web server (soalab serve does, unless --control-in-process)",
    )
    rehearsal: bool = Field(
        False, description="a scripted participant drives every trial (a dry run, no people)"
    )
    rehearsal_speed: float = Field(
        1.0,
        ge=1.0,
        le=20.0,
        description="how much faster than real time a rehearsal runs (needs rehearsal)",
    )

    @field_validator("database_url")
    @classmethod
    def _url_has_a_scheme(cls, url: str | None) -> str | None:
        if url is not None and "://" not in url:
            raise ValueError(
                f"not a database URL: {url!r} (expected e.g. sqlite:///data/soalab.db or "
                "postgresql+psycopg://user@127.0.0.1:5432/db)"
            )
        return url

    @field_validator("viser_host")
    @classmethod
    def _views_on_loopback(cls, host: str) -> str:
        if not is_loopback(host):
            raise ValueError(
                f"the 3D views listen on loopback only, not {host!r}: other computers open "
                "them through the service (the panel's display link, /view/display/<token>/; "
                "the experimenter's view at /view/experimenter/), so unset SOALAB_VISER_HOST"
            )
        return host

    @model_validator(mode="after")
    def _ports_differ(self) -> Settings:
        ports = [p for p in (self.port, self.viser_port, self.viser_experimenter_port) if p]
        if len(set(ports)) != len(ports):
            raise ValueError(
                f"port ({self.port}), viser_port ({self.viser_port}) and "
                f"viser_experimenter_port ({self.viser_experimenter_port}) must differ"
            )
        return self

    @model_validator(mode="after")
    def _speed_needs_rehearsal(self) -> Settings:
        if self.rehearsal_speed != 1.0 and not self.rehearsal:
            raise ValueError(
                "rehearsal_speed > 1 needs rehearsal: a person's input would be stale "
                "on a clock that runs faster than real time"
            )
        return self

    @model_validator(mode="after")
    def _speed_needs_the_twin(self) -> Settings:
        if self.rehearsal_speed != 1.0 and self.robot != "twin":
            raise ValueError(
                f"rehearsal_speed > 1 runs on the twin only: the {self.robot} moves in real "
                "time (use rehearsal_speed 1 with it)"
            )
        return self

    @property
    def loopback_only(self) -> bool:
        """Is the web service reachable from this machine only (no login needed)?"""
        return is_loopback(self.host)

    @property
    def resolved_database_url(self) -> str:
        """The database URL in force (the SQLite file in ``data_dir`` by default)."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'soalab.db').resolve()}"
