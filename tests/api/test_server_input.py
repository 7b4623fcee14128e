"""`--input server`: the service's own reader thread drives the arm, under the hub's lease.

There is no input device here, so the reader is handed a stand-in for an
opened evdev device (a pipe to wake ``select``, synthetic ``InputEvent``
reports, ``ENODEV`` when unplugged); everything behind it is the running
service: hub, loop on the twin, API, WebSocket lease.
"""

from __future__ import annotations

import errno
import json
import os
import time
from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient

evdev = pytest.importorskip("evdev", reason="python-evdev is Linux only")

from evdev import InputEvent, ecodes  # noqa: E402

from backend.control.service import wait_until  # noqa: E402
from backend.inputs.axes import AxisRange  # noqa: E402
from backend.inputs.server_devices import (  # noqa: E402
    DEFAULT_STICK_MAPPING,
    SERVER_CLIENT,
    AttachedDevice,
    DeviceDecoder,
    device_key,
)
from backend.main import create_app  # noqa: E402
from tests.api.conftest import make_settings  # noqa: E402
from tests.api.test_ws import NEUTRAL, receive, start_trial  # noqa: E402

STICK_KEY = device_key("Logitech Extreme 3D", 0x046D, 0xC215)


class OpenedDevice:
    """What the reader needs of an opened ``evdev.InputDevice``: fd, read, state, close."""

    def __init__(self) -> None:
        self.fd, self._wake = os.pipe()
        self._events: list[InputEvent] = []
        self._gone = False

    def push(self, *changes: tuple[int, int, int]) -> None:
        t = time.monotonic()
        sec, usec = int(t), int((t % 1) * 1e6)
        self._events += [InputEvent(sec, usec, k, c, v) for k, c, v in changes]
        self._events.append(InputEvent(sec, usec, ecodes.EV_SYN, ecodes.SYN_REPORT, 0))
        os.write(self._wake, b"x")

    def unplug(self) -> None:
        self._gone = True
        os.write(self._wake, b"x")

    def read(self) -> list[InputEvent]:
        os.read(self.fd, 4096)
        if self._gone:
            raise OSError(errno.ENODEV, "No such device")
        events, self._events = self._events, []
        return events

    def active_keys(self) -> list[int]:
        return []

    def close(self) -> None:
        os.close(self.fd)
        os.close(self._wake)


def plug_in_stick(client: TestClient) -> OpenedDevice:
    device = OpenedDevice()
    decoder = DeviceDecoder(
        {ecodes.ABS_X: AxisRange(0, 1023, 63), ecodes.ABS_Y: AxisRange(0, 1023, 63)},
        {ecodes.ABS_X: 512, ecodes.ABS_Y: 512},
        [ecodes.BTN_TRIGGER],
    )
    attached = AttachedDevice(STICK_KEY, "stick", decoder, DEFAULT_STICK_MAPPING, path="/x")
    client.app.state.runtime.server_devices._new.put((attached, device))
    return device


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings = make_settings(tmp_path_factory.mktemp("soalab-server-input"), input="server")
    with TestClient(create_app(settings), base_url="http://127.0.0.1") as c:
        yield c


def test_server_devices_hold_the_lease_and_the_panel_says_what_is_plugged_in(client):
    state = client.get("/api/state").json()
    assert state["input"] == "server"
    assert state["driver"] == SERVER_CLIENT
    assert state["server_devices"]["devices"] == []
    with client.websocket_connect("ws://127.0.0.1/ws/input?name=page") as ws:
        lease = receive(ws, "lease")
        assert lease["driver"] is False and lease["holder"] == SERVER_CLIENT
        ws.send_text(json.dumps(NEUTRAL))
        assert "does not hold the driving lease" in receive(ws, "error")["error"]


def test_the_stick_drives_stops_when_unplugged_and_drives_again_when_back(client):
    start_trial(client, alpha_mode="fixed", alpha=0.0)
    stick = plug_in_stick(client)
    live = lambda: client.get("/api/state").json()  # noqa: E731
    assert wait_until(lambda: live()["server_devices"]["devices"] != [], 2.0)
    x0 = live()["p_tcp"][0]
    stick.push((ecodes.EV_ABS, ecodes.ABS_Y, 0))  # fully forward, then held there
    assert wait_until(lambda: live()["p_tcp"][0] > x0 + 0.02, 3.0)
    assert live()["stale_input"] is False  # held still, the reader restamps the input
    (listed,) = client.get("/api/server-devices").json()
    assert listed["key"] == STICK_KEY and listed["role"] == "stick"
    y_axis = next(a for a in listed["axes"] if a["name"] == "ABS_Y")
    assert (y_axis["value"], y_axis["min"], y_axis["max"]) == (0, 0, 1023)
    assert listed["buttons"] == [{"index": 0, "name": "BTN_TRIGGER", "pressed": False}]
    stick.unplug()
    assert wait_until(lambda: live()["stale_input"], 1.0)
    state = live()
    assert state["server_devices"]["missing"] == {"stick": STICK_KEY}
    assert state["driver"] == SERVER_CLIENT
    x1 = live()["p_tcp"][0]
    time.sleep(0.3)
    assert abs(live()["p_tcp"][0] - x1) < 0.002  # the arm holds
    again = plug_in_stick(client)
    again.push((ecodes.EV_ABS, ecodes.ABS_Y, 0))
    assert wait_until(lambda: live()["p_tcp"][0] > x1 + 0.02, 3.0)
    assert live()["server_devices"]["missing"] == {}
    client.post("/api/trials/current/stop")


def test_the_panel_switches_the_input_between_trials_only(client):
    start_trial(client, alpha_mode="fixed", alpha=0.0)
    res = client.put("/api/input", json={"input": "page"})
    assert res.status_code == 409 and "stop the trial first" in res.json()["detail"]
    assert client.get("/api/state").json()["input"] == "server"  # nothing changed
    client.post("/api/trials/current/stop")
    assert client.put("/api/input", json={"input": "bluetooth"}).status_code == 422

    assert client.put("/api/input", json={"input": "page"}).json() == {"input": "page"}
    state = client.get("/api/state").json()
    assert state["input"] == "page" and "server_devices" not in state
    assert state["driver"] != SERVER_CLIENT  # the devices gave the lease back
    assert client.get("/api/server-devices").status_code == 409
    with client.websocket_connect("ws://127.0.0.1/ws/input?name=page") as ws:
        assert receive(ws, "lease")["driver"] is True  # a page may drive now
        assert client.put("/api/input", json={"input": "server"}).status_code == 200
        assert wait_until(lambda: receive(ws, "lease")["holder"] == SERVER_CLIENT, 5.0)
    state = client.get("/api/state").json()
    assert state["input"] == "server" and state["driver"] == SERVER_CLIENT


def test_the_runtime_names_the_server_devices_client_as_they_do():
    from backend.runtime import SERVER_INPUT_CLIENT  # noqa: PLC0415

    assert SERVER_INPUT_CLIENT == SERVER_CLIENT
