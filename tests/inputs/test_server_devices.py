"""Server devices: synthetic evdev event streams through the real decoding, hub and loop.

No device is needed: the events are ``evdev.InputEvent`` as the kernel hands
them over, fed to the same ``ServerParticipant`` the reader thread feeds.
Where ``/dev/uinput`` exists, a virtual joystick goes through the real reader
and rescan threads as well.
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

evdev = pytest.importorskip("evdev", reason="python-evdev is Linux only")

from evdev import InputEvent, ecodes  # noqa: E402

from backend.control.loop import ControlLoop, LoopConfig, SimulatedClock  # noqa: E402
from backend.inputs.axes import AxisRange  # noqa: E402
from backend.inputs.hub import InputHub  # noqa: E402
from backend.inputs.server_devices import (  # noqa: E402
    DEFAULT_DIAL_MAPPING,
    DEFAULT_STICK_MAPPING,
    ENCODERS,
    SERVER_CLIENT,
    AttachedDevice,
    DeviceDecoder,
    EncoderProfile,
    ServerDevices,
    ServerParticipant,
    classify,
    device_key,
)
from backend.storage.recorder import MemoryRecorder  # noqa: E402
from sim.tasks import goal_position  # noqa: E402

PERIOD = 1.0 / 500.0
#: Where the kernel's clock stands when the loop's clock reads 0 (any offset will do).
KERNEL_OFFSET = 12_345.0
STICK_BUTTONS = [ecodes.BTN_TRIGGER, ecodes.BTN_THUMB, ecodes.BTN_THUMB2, ecodes.BTN_TOP]
POWERMATE = (0x077D, 0x0410)


class Clocks:
    """The loop's clock and the kernel's, a fixed offset apart."""

    def __init__(self) -> None:
        self.loop = SimulatedClock()

    def kernel(self) -> float:
        return self.loop.now() + KERNEL_OFFSET


def stick_decoder() -> DeviceDecoder:
    """The Logitech Extreme 3D Pro as evdev reports it, at rest, throttle half way."""
    ranges = {
        ecodes.ABS_X: AxisRange(0, 1023, 63),
        ecodes.ABS_Y: AxisRange(0, 1023, 63),
        ecodes.ABS_RZ: AxisRange(0, 255, 15),
        ecodes.ABS_THROTTLE: AxisRange(0, 255, 0),
        ecodes.ABS_HAT0X: AxisRange(-1, 1, 0),
    }
    values = {ecodes.ABS_X: 512, ecodes.ABS_Y: 512, ecodes.ABS_RZ: 128, ecodes.ABS_THROTTLE: 128}
    return DeviceDecoder(ranges, values, STICK_BUTTONS)


def frame(t_kernel: float, *changes: tuple[int, int, int]) -> list[InputEvent]:
    """One report: ``changes`` as (type, code, value), then SYN_REPORT, all at ``t_kernel``."""
    sec, usec = int(t_kernel), round((t_kernel % 1) * 1e6)
    events = [InputEvent(sec, usec, kind, code, value) for kind, code, value in changes]
    return [*events, InputEvent(sec, usec, ecodes.EV_SYN, ecodes.SYN_REPORT, 0)]


def attach_stick(participant: ServerParticipant) -> AttachedDevice:
    stick = AttachedDevice(
        device_key("Logitech Extreme 3D", 0x046D, 0xC215),
        "stick",
        stick_decoder(),
        DEFAULT_STICK_MAPPING,
    )
    participant.attach(stick)
    return stick


def attach_powermate(participant: ServerParticipant, steps: int = 100) -> AttachedDevice:
    dial = AttachedDevice(
        device_key("Griffin PowerMate", *POWERMATE),
        "dial",
        DeviceDecoder({}, {}, [ecodes.BTN_0]),
        DEFAULT_STICK_MAPPING,
        EncoderProfile(steps),
    )
    participant.attach(dial)
    return dial


@pytest.fixture
def rig() -> tuple[Clocks, InputHub, ServerParticipant]:
    clocks = Clocks()
    hub = InputHub(clocks.loop.now)
    return clocks, hub, ServerParticipant(hub, clocks.loop.now, clocks.kernel)


def test_the_extreme_3d_pro_defaults_give_the_papers_axes(rig):
    clocks, hub, participant = rig
    attach_stick(participant)
    participant.feed(
        "stick",
        frame(
            clocks.kernel(),
            (ecodes.EV_ABS, ecodes.ABS_Y, 0),  # pushed fully forward
            (ecodes.EV_ABS, ecodes.ABS_X, 1023),  # and fully right
            (ecodes.EV_ABS, ecodes.ABS_RZ, 0),  # twisted fully left
            (ecodes.EV_ABS, ecodes.ABS_THROTTLE, 0),  # throttle fully forward
            (ecodes.EV_KEY, ecodes.BTN_TRIGGER, 1),
        ),
    )
    state = hub.read(clocks.loop.now())
    assert state is not None
    assert (state.x, state.y, state.twist, state.grasp) == (1.0, 1.0, -1.0, True)
    assert state.alpha == 1.0  # the throttle is an absolute dial: forward is alpha 1
    assert hub.dial_status().absolute is True
    assert hub.driver == SERVER_CLIENT
    participant.feed(
        "stick",
        frame(
            clocks.kernel(),
            (ecodes.EV_ABS, ecodes.ABS_Y, 540),  # within the flat band: at rest
            (ecodes.EV_ABS, ecodes.ABS_X, 0),
            (ecodes.EV_ABS, ecodes.ABS_THROTTLE, 255),
            (ecodes.EV_KEY, ecodes.BTN_TRIGGER, 0),
        ),
    )
    state = hub.read(clocks.loop.now())
    assert state is not None
    assert (state.x, state.y, state.grasp, state.alpha) == (-1.0, 0.0, False, 0.0)


def test_each_input_carries_the_kernels_event_time_on_the_loops_clock(rig):
    clocks, hub, participant = rig
    attach_stick(participant)
    clocks.loop.sleep_until(2.0)
    # The reader picks the report up 30 ms after the kernel stamped it.
    participant.feed("stick", frame(clocks.kernel() - 0.030, (ecodes.EV_ABS, ecodes.ABS_X, 0)))
    state = hub.read(clocks.loop.now())
    assert state is not None
    assert state.t_read == pytest.approx(2.0 - 0.030, abs=1e-6)
    # A kernel time ahead of the loop's (clocks a hair apart) is taken as now, never later.
    participant.feed("stick", frame(clocks.kernel() + 0.5, (ecodes.EV_ABS, ecodes.ABS_X, 1023)))
    state = hub.read(clocks.loop.now())
    assert state is not None and state.t_read == 2.0


def test_values_apply_together_at_the_report_and_a_dropped_buffer_is_discarded(rig):
    clocks, hub, participant = rig
    stick = attach_stick(participant)
    t = clocks.kernel()
    half = [InputEvent(int(t), 0, ecodes.EV_ABS, ecodes.ABS_X, 0)]
    assert participant.feed("stick", half) is False  # no SYN_REPORT yet: nothing applies
    assert hub.read(0.0) is None
    dropped = [
        InputEvent(int(t), 0, ecodes.EV_SYN, ecodes.SYN_DROPPED, 0),
        InputEvent(int(t), 0, ecodes.EV_ABS, ecodes.ABS_Y, 0),
        InputEvent(int(t), 0, ecodes.EV_SYN, ecodes.SYN_REPORT, 0),
    ]
    assert participant.feed("stick", dropped) is False
    assert stick.decoder.needs_resync  # the reader asks the device for its state now
    stick.decoder.resync({ecodes.ABS_Y: 1023}, [ecodes.BTN_THUMB])
    participant.refresh()
    state = hub.read(clocks.loop.now())
    assert state is not None
    assert (state.x, state.y, state.grasp) == (0.0, -1.0, False)  # the partial frame is gone


def test_stick_and_powermate_make_one_participant_and_the_dial_starts_at_each_reset(rig):
    clocks, hub, participant = rig
    attach_stick(participant)
    dial = attach_powermate(participant, steps=100)
    hub.reset_dial(0.2)  # a trial is armed at alpha 0.2
    participant.feed("dial", frame(clocks.kernel(), (ecodes.EV_REL, ecodes.REL_DIAL, 5)))
    state = hub.read(0.0)
    assert state is not None
    assert state.alpha == pytest.approx(0.25)  # the encoder counts from the trial's alpha
    assert hub.dial_status().absolute is False
    participant.feed("stick", frame(clocks.kernel(), (ecodes.EV_ABS, ecodes.ABS_THROTTLE, 0)))
    state = hub.read(0.0)
    assert state is not None
    assert state.alpha == pytest.approx(0.25)  # with a dial device the throttle is no dial
    hub.reset_dial(0.7)
    state = hub.read(0.0)
    assert state is not None and state.alpha == 0.7  # at once, before the devices speak
    participant.refresh()
    participant.feed("dial", frame(clocks.kernel(), (ecodes.EV_REL, ecodes.REL_DIAL, -10)))
    state = hub.read(0.0)
    assert state is not None and state.alpha == pytest.approx(0.6)
    assert dial.decoder.rel == []  # every step was taken once


def test_known_encoders_have_their_reporting_style():
    assert ENCODERS[POWERMATE].modulus is None
    assert ENCODERS[(0x0B33, 0x0020)].modulus == 256


def test_roles_from_capabilities():
    stick = {
        ecodes.EV_ABS: [ecodes.ABS_X, ecodes.ABS_Y, ecodes.ABS_RZ, ecodes.ABS_THROTTLE],
        ecodes.EV_KEY: STICK_BUTTONS,
    }
    powermate = {ecodes.EV_REL: [ecodes.REL_DIAL], ecodes.EV_KEY: [ecodes.BTN_0]}
    potentiometer = {ecodes.EV_ABS: [ecodes.ABS_X], ecodes.EV_KEY: [ecodes.BTN_TRIGGER]}
    keyboard = {ecodes.EV_KEY: [ecodes.KEY_A, ecodes.KEY_SPACE]}
    mouse = {ecodes.EV_REL: [ecodes.REL_X, ecodes.REL_Y], ecodes.EV_KEY: [ecodes.BTN_LEFT]}
    touchpad = {ecodes.EV_ABS: [ecodes.ABS_X, ecodes.ABS_Y], ecodes.EV_KEY: [ecodes.BTN_TOUCH]}
    assert classify(stick) == "stick"
    assert classify(powermate) == "dial"
    assert classify(potentiometer) == "dial"
    assert classify(keyboard) is None
    assert classify(mouse) is None
    assert classify(touchpad) is None


def test_an_absolute_dial_device_reports_alpha_that_must_be_brought_to_the_start(rig):
    _clocks, hub, participant = rig
    attach_stick(participant)
    pot = AttachedDevice(
        device_key("Arduino Leonardo", 0x2341, 0x8036),
        "dial",
        DeviceDecoder({ecodes.ABS_X: AxisRange(0, 1023)}, {ecodes.ABS_X: 256}, []),
        DEFAULT_DIAL_MAPPING,
    )
    participant.attach(pot)
    hub.reset_dial(0.5)
    participant.refresh()
    state = hub.read(0.0)
    assert state is not None
    assert state.alpha == pytest.approx(256 / 1023)  # not reset: it reads where it stands
    status = hub.dial_status()
    assert status.absolute is True and status.reading == pytest.approx(256 / 1023)


def test_an_unplugged_device_drops_the_input_until_it_is_back_and_keeps_the_lease(rig):
    _clocks, hub, participant = rig
    attach_stick(participant)
    attach_powermate(participant)
    participant.refresh()
    assert hub.read(0.0) is not None
    participant.detach("dial", "ENODEV")
    assert hub.read(0.0) is None
    assert participant.refresh() is False  # the stick alone is not the participant's input
    assert hub.read(0.0) is None
    assert hub.driver == SERVER_CLIENT  # the panel shows who drives, and why it holds still
    attach_powermate(participant)  # plugged in again: found by the rescan
    assert participant.refresh() is True
    assert hub.read(0.0) is not None


def test_a_page_holding_the_lease_is_not_overridden_and_a_free_lease_is_taken():
    clocks = Clocks()
    hub = InputHub(clocks.loop.now)
    hub.connect("panel-1")
    participant = ServerParticipant(hub, clocks.loop.now, clocks.kernel)
    attach_stick(participant)
    assert participant.refresh() is False
    assert hub.driver == "panel-1" and hub.read(0.0) is None
    hub.release("panel-1")
    assert participant.refresh() is True
    assert hub.driver == SERVER_CLIENT


def _loop(twin_robot, hub: InputHub, clocks: Clocks) -> tuple[ControlLoop, MemoryRecorder]:
    twin_robot.reset("cylinder", "far")
    recorder = MemoryRecorder()
    loop = ControlLoop(
        twin_robot,
        hub,
        recorder,
        goal_position("cylinder", "far"),
        config=LoopConfig(alpha_fixed=0.0),
        clock=clocks.loop,
    )
    return loop, recorder


def _run(loop: ControlLoop, clocks: Clocks, until: float, each_tick=None) -> None:
    while clocks.loop.now() < until - 1e-9:
        if each_tick is not None:
            each_tick()
        loop.tick(clocks.loop.now())
        clocks.loop.sleep_until(clocks.loop.now() + PERIOD)


@pytest.mark.parametrize("how", ["unplugged", "stops reporting"])
def test_the_arm_stops_within_the_timeout_and_one_tick_and_drives_again_when_back(
    twin_robot, rig, how
):
    clocks, hub, participant = rig
    attach_stick(participant)
    participant.feed("stick", frame(clocks.kernel(), (ecodes.EV_ABS, ecodes.ABS_X, 0)))
    loop, recorder = _loop(twin_robot, hub, clocks)
    refresh = lambda: participant.refresh_if_idle(0.02)  # noqa: E731  (the reader's restamp)
    _run(loop, clocks, 0.5, refresh)
    moving = [s for s in recorder.samples if np.linalg.norm(s.v_sent) > 0.02]
    assert moving, "the stick held left should move the arm"
    last_read = hub.read(0.0).t_read
    if how == "unplugged":
        participant.detach("stick", "ENODEV")
        deadline = clocks.loop.now() + PERIOD
    else:
        deadline = last_read + 0.1 + PERIOD  # the reader stopped: no restamps come
    _run(loop, clocks, 1.0)
    after = [s for s in recorder.samples if s.t >= deadline - 1e-9]
    assert after and all(s.stale_input and not np.any(s.v_sent) for s in after)
    if how == "unplugged":
        attach_stick(participant)
        participant.feed("stick", frame(clocks.kernel(), (ecodes.EV_ABS, ecodes.ABS_X, 0)))
    n = len(recorder.samples)
    _run(loop, clocks, 1.2, refresh)
    again = recorder.samples[n:]
    assert not any(s.stale_input for s in again)
    assert np.linalg.norm(again[-1].v_sent) > 0.02  # driving again, no restart


@pytest.mark.skipif(
    not os.access("/dev/uinput", os.W_OK),
    reason="no writable /dev/uinput here: the virtual joystick test needs the uinput module "
    "and write access to /dev/uinput",
)
def test_a_virtual_joystick_drives_through_the_reader_and_is_found_again_after_unplug():
    abs_axis = lambda hi, flat: evdev.AbsInfo(0, 0, hi, 0, flat, 0)  # noqa: E731
    caps = {
        ecodes.EV_KEY: STICK_BUTTONS,
        ecodes.EV_ABS: [
            (ecodes.ABS_X, abs_axis(1023, 63)),
            (ecodes.ABS_Y, abs_axis(1023, 63)),
            (ecodes.ABS_RZ, abs_axis(255, 15)),
            (ecodes.ABS_THROTTLE, abs_axis(255, 0)),
        ],
    }
    hub = InputHub(time.perf_counter)
    devices = ServerDevices(hub, time.perf_counter).start()
    try:
        for _ in range(2):  # plugged in, unplugged, plugged in again
            with evdev.UInput(caps, name="soalab test stick", vendor=0x046D, product=0xC215) as ui:
                deadline = time.monotonic() + 5.0
                state = None
                while time.monotonic() < deadline:
                    ui.write(ecodes.EV_ABS, ecodes.ABS_X, 1023)
                    ui.syn()
                    time.sleep(0.05)
                    state = hub.read(time.perf_counter())
                    if state is not None and state.x == 1.0:
                        break
                assert state is not None and state.x == 1.0
            deadline = time.monotonic() + 2.0
            while hub.read(0.0) is not None and time.monotonic() < deadline:
                time.sleep(0.01)
            assert hub.read(0.0) is None  # unplugged: no input
    finally:
        devices.stop()


def test_devices_explains_a_machine_without_input_devices(tmp_path, capsys):
    from backend.cli import main  # noqa: PLC0415

    assert main(["devices", "--input-dir", str(tmp_path / "input")]) == 1
    out = capsys.readouterr().out
    assert "there is no" in out and "--device" in out


def test_devices_explains_an_empty_list_caused_by_permissions(tmp_path):
    from backend.inputs.server_devices import list_input_devices  # noqa: PLC0415

    for name in ("event3", "event12"):
        (tmp_path / name).touch()

    def refused(path: str):
        raise PermissionError(13, "Permission denied", path)

    listing = list_input_devices(str(tmp_path), open_device=refused)
    assert listing.devices == []
    assert listing.unreadable == [str(tmp_path / "event3"), str(tmp_path / "event12")]
    assert listing.problem is not None
    assert "may not read them" in listing.problem and "udev rule" in listing.problem


def test_a_device_on_the_wall_clock_is_mapped_by_its_own_clock(rig):
    clocks, hub, participant = rig
    wall = lambda: clocks.loop.now() + 1.7e9  # noqa: E731  (EVIOCSCLOCKID refused)
    stick = AttachedDevice(
        "old kernel stick", "stick", stick_decoder(), DEFAULT_STICK_MAPPING, now_kernel=wall
    )
    participant.attach(stick)
    clocks.loop.sleep_until(1.0)
    participant.feed("stick", frame(wall() - 0.010, (ecodes.EV_ABS, ecodes.ABS_X, 0)))
    state = hub.read(clocks.loop.now())
    assert state is not None and state.t_read == pytest.approx(0.990, abs=1e-5)


def test_a_mapping_saved_for_a_server_device_applies_at_the_next_rescan(tmp_path):
    from backend.inputs.mappings import GamepadMappings  # noqa: PLC0415
    from backend.inputs.server_devices import EVDEV_OS  # noqa: PLC0415

    clocks = Clocks()
    hub = InputHub(clocks.loop.now)
    mappings = GamepadMappings(tmp_path / "gamepad_mappings.json")
    devices = ServerDevices(
        hub,
        clocks.loop.now,
        mapping_for=lambda key: mappings.get(key, EVDEV_OS),
        input_dir=str(tmp_path),
    )
    participant = devices.participant
    participant._now_kernel = clocks.kernel
    stick = attach_stick(participant)
    devices._open["/dev/input/event7"] = (stick, None)  # as the reader holds it
    participant.feed("stick", frame(clocks.kernel(), (ecodes.EV_ABS, ecodes.ABS_RZ, 255)))
    assert hub.read(0.0).twist == 1.0
    swapped = DEFAULT_STICK_MAPPING.model_copy(
        update={"gamepad_id": stick.key, "twist_axis": ecodes.ABS_X, "invert_twist": True}
    )
    mappings.save(swapped)
    devices.scan_once()
    participant.refresh()
    assert hub.read(0.0).twist == 0.0  # the twist is x now (at rest), ABS_RZ no longer counts
    assert GamepadMappings(tmp_path / "gamepad_mappings.json").get(stick.key, EVDEV_OS) == swapped


def test_buttons_are_named_for_what_they_are_not_their_range():
    from backend.inputs.server_devices import _name  # noqa: PLC0415

    assert _name(ecodes.BTN, ecodes.BTN_TRIGGER) == "BTN_TRIGGER"
    assert _name(ecodes.BTN, ecodes.BTN_SOUTH) == "BTN_A"
    assert _name(ecodes.BTN, ecodes.BTN_0) == "BTN_0"
    assert _name(ecodes.ABS, ecodes.ABS_THROTTLE) == "ABS_THROTTLE"
