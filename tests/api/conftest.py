"""The whole service in-process: FastAPI app, control loop on the twin, viser views, SQLite."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from backend.bench_server import free_ports
from backend.config import Settings
from backend.main import create_app


def make_settings(data_dir: Path, **overrides: object) -> Settings:
    """Settings for a test service on free ports, data in ``data_dir``."""
    port, viser_port, viser_experimenter_port = free_ports(3)
    values: dict[str, object] = {
        "data_dir": data_dir,
        "port": port,
        "viser_port": viser_port,
        "viser_experimenter_port": viser_experimenter_port,
    }
    values.update(overrides)
    return Settings(**values)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """A running service (one per test module: starting it builds the twin and views)."""
    settings = make_settings(tmp_path_factory.mktemp("soalab-data"))
    with TestClient(create_app(settings), base_url="http://127.0.0.1") as c:
        yield c
