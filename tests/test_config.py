"""Settings from the environment: what docker compose passes must start the service."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from backend.config import Settings, is_loopback


def test_empty_variables_count_as_unset(monkeypatch: pytest.MonkeyPatch):
    # docker-compose.yml passes `${SOALAB_DATABASE_URL:-}`: empty when the user set nothing.
    monkeypatch.setenv("SOALAB_DATABASE_URL", "")
    monkeypatch.setenv("SOALAB_EXPERIMENTER_SECRET", "")
    s = Settings()
    assert s.database_url is None and s.experimenter_secret is None
    assert s.resolved_database_url.startswith("sqlite:///")


def test_bad_values_are_refused_with_the_setting_named(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv("SOALAB_DATABASE_URL", "data/soalab.db")
    with pytest.raises(ValidationError, match="not a database URL"):
        Settings()
    monkeypatch.delenv("SOALAB_DATABASE_URL")
    monkeypatch.setenv("SOALAB_EXPERIMENTER_SECRET", "short")
    with pytest.raises(ValidationError, match="experimenter_secret"):
        Settings()


def test_a_faster_clock_needs_the_rehearsal():
    with pytest.raises(ValidationError, match="needs rehearsal"):
        Settings(rehearsal_speed=4.0)
    assert Settings(rehearsal=True, rehearsal_speed=4.0).rehearsal_speed == 4.0


@pytest.mark.parametrize("robot", ["gen3", "gen3-emulator"])
def test_a_faster_clock_runs_on_the_twin_only(robot: str):
    with pytest.raises(ValidationError, match=f"twin only: the {robot} moves in real time"):
        Settings(robot=robot, rehearsal=True, rehearsal_speed=4.0)
    assert Settings(robot=robot, rehearsal=True).rehearsal_speed == 1.0


@pytest.mark.parametrize(
    ("host", "loopback"),
    [
        ("127.0.0.1", True),
        ("127.1.2.3", True),
        ("::1", True),
        ("[::1]", True),
        ("localhost", True),
        ("0.0.0.0", False),
        ("192.168.1.20", False),
        ("::", False),
        ("lab-pc.local", False),
    ],
)
def test_loopback_addresses(host: str, loopback: bool):
    assert is_loopback(host) is loopback
    assert Settings(host=host).loopback_only is loopback


def test_the_input_is_a_page_or_the_server():
    assert Settings().input == "page"
    assert Settings(input="server").input == "server"
    with pytest.raises(ValidationError, match="input"):
        Settings(input="bluetooth")  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match="server_dial_steps"):
        Settings(server_dial_steps=0)
