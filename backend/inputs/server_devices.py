"""The participant's stick and dial plugged into the service's own computer (Linux, evdev).

A hidden browser tab sends no gamepad input, so in the lab the stick and the
dial can be read by the service itself from ``/dev/input/event*`` with
python-evdev (this module needs it; the service imports it only when asked:
``soalab serve --input server`` and ``soalab devices``).

Roles. A device is *the stick* when it has ``ABS_X`` and ``ABS_Y`` and a
joystick or gamepad button (the Logitech Extreme 3D Pro); *a relative dial*
when it has ``REL_DIAL`` (Griffin PowerMate, Contour ShuttleXpress); *an
absolute dial* when it has an absolute axis and no stick or keyboard (an
Arduino potentiometer). Keyboards and mice are never opened for reading.
One stick and one dial make one participant's input (two devices, or the
stick alone: its throttle is then an absolute dial). What a device's axes
and buttons mean comes from the mapping file (``GamepadMapping`` with ``os``
``"linux-evdev"``, keyed by ``device_key``: the name and USB ids, as a
browser names a gamepad); axes are numbered by their ``ABS_*`` code, buttons
by their place among the device's buttons in code order (``BTN_TRIGGER``
first). Each axis is scaled by the device's own minimum, maximum and flat.

The hub. The devices are one client of the ``InputHub``, ``SERVER_CLIENT``:
they drive under the same lease as a page and follow the same dial protocol
(a relative dial starts every trial at the hub's reset alpha, an absolute
one must be brought there). Each input's ``t_read`` is the kernel's time of
its newest event (``EVIOCSCLOCKID`` to ``CLOCK_MONOTONIC``, else the wall
clock) mapped onto the loop's clock; while nothing moves, the reader
restamps the input every ``REFRESH_S`` to say the device is still there.

Staleness. A device that is unplugged (its read fails) drops the input at
once, and the loop stops the arm at its next tick; a reader that stops
restamping lets the input age past the loop's timeout. A participant's
device that was seen once is required from then on: the input stays dropped
until it is back. A rescan thread looks for new devices every ``RESCAN_S``,
so a device plugged in again is found without a restart.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import glob
import logging
import os
import queue
import select
import struct
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Literal

import evdev
from evdev import ecodes

from backend.api.schemas import GamepadMapping
from backend.inputs.axes import AxisRange, EncoderDial, scale_centered, scale_unit
from backend.inputs.hub import InputHub, NotDriverError

log = logging.getLogger(__name__)

#: The hub client the server devices drive as.
SERVER_CLIENT = "server devices"
#: The ``os`` of a server device's mapping (its axes are ``ABS_*`` codes).
EVDEV_OS = "linux-evdev"
#: While nothing moves, the input is restamped this often (s); well under the loop's timeout.
REFRESH_S = 0.02
#: How often the rescan thread looks for devices plugged in (s).
RESCAN_S = 1.0
INPUT_DIR = "/dev/input"

Role = Literal["stick", "dial"]

#: The Logitech Extreme 3D Pro on evdev: x ABS_X, y ABS_Y (0 is forward, hence inverted),
#: twist ABS_RZ, throttle ABS_THROTTLE as the dial (0 forward: inverted, forward is alpha 1),
#: trigger the first button (BTN_TRIGGER). The same senses as a page's default mapping.
DEFAULT_STICK_MAPPING = GamepadMapping(
    gamepad_id="default",
    os=EVDEV_OS,
    x_axis=ecodes.ABS_X,
    y_axis=ecodes.ABS_Y,
    twist_axis=ecodes.ABS_RZ,
    dial_axis=ecodes.ABS_THROTTLE,
    grasp_button=0,
    invert_x=False,
    invert_y=True,
    invert_twist=False,
    invert_dial=True,
)

#: A dial device without a saved mapping: its first absolute axis, minimum is alpha 0.
DEFAULT_DIAL_MAPPING = DEFAULT_STICK_MAPPING.model_copy(
    update={"gamepad_id": "default dial", "dial_axis": None, "invert_dial": False}
)


@dataclass(frozen=True)
class EncoderProfile:
    """How a relative encoder reports: steps for alpha's full range, counter modulus or None."""

    steps_full_range: int
    modulus: int | None = None


#: Known encoders by (vendor, product): the PowerMate reports steps since the last report
#: (a turn is about 100), the ShuttleXpress's jog wheel a position counter that wraps at
#: 256 (10 detents a turn; two turns span alpha).
ENCODERS: dict[tuple[int, int], EncoderProfile] = {
    (0x077D, 0x0410): EncoderProfile(100),  # Griffin PowerMate
    (0x0B33, 0x0020): EncoderProfile(20, modulus=256),  # Contour ShuttleXpress
}
DEFAULT_ENCODER = EncoderProfile(100)

_JOYSTICK_BUTTONS = range(ecodes.BTN_JOYSTICK, ecodes.BTN_DIGI)  # joystick and gamepad
_EVIOCSCLOCKID = 0x400445A0  # _IOW('E', 0xa0, int)


def device_key(name: str, vendor: int, product: int) -> str:
    """A device's mapping key: its name and USB ids, as Chromium names a gamepad."""
    return f"{name} (Vendor: {vendor:04x} Product: {product:04x})"


def classify(capabilities: dict[int, list[Any]]) -> Role | None:
    """The role of a device with these capabilities (``InputDevice.capabilities()``), if any."""
    abs_codes = {c[0] if isinstance(c, tuple) else c for c in capabilities.get(ecodes.EV_ABS, [])}
    keys = set(capabilities.get(ecodes.EV_KEY, []))
    rels = set(capabilities.get(ecodes.EV_REL, []))
    if {ecodes.ABS_X, ecodes.ABS_Y} <= abs_codes and any(k in _JOYSTICK_BUTTONS for k in keys):
        return "stick"
    if ecodes.REL_DIAL in rels:
        return "dial"
    keyboard = ecodes.KEY_A in keys or ecodes.KEY_SPACE in keys
    pointer = ecodes.BTN_LEFT in keys or ecodes.BTN_TOUCH in keys
    if abs_codes and not keyboard and not pointer:
        return "dial"
    return None


class DeviceDecoder:
    """One device's events to its current values, applied at each ``SYN_REPORT``.

    ``ranges``: each absolute axis's range by code; ``values``: their values
    now; ``buttons``: the device's buttons (codes, any order); ``pressed``:
    those held now. ``feed`` takes events in order; at a ``SYN_REPORT`` the
    frame's values apply together and ``t_kernel`` is its time (s, the
    kernel's clock). After a ``SYN_DROPPED`` the kernel's buffer overran:
    events until the next report are discarded and ``needs_resync`` asks the
    reader to ``resync`` from the device's state.
    """

    def __init__(
        self,
        ranges: dict[int, AxisRange],
        values: dict[int, int],
        buttons: Iterable[int],
        pressed: Iterable[int] = (),
    ) -> None:
        self.ranges = dict(ranges)
        self.values = {
            code: values.get(code, (r.minimum + r.maximum) // 2) for code, r in ranges.items()
        }
        self.buttons = sorted(buttons)
        self.pressed = set(pressed) & set(self.buttons)
        #: Relative steps committed and not yet taken: (code, value) in order.
        self.rel: list[tuple[int, int]] = []
        self.t_kernel: float | None = None
        self.needs_resync = False
        self._pending_abs: dict[int, int] = {}
        self._pending_keys: dict[int, bool] = {}
        self._pending_rel: list[tuple[int, int]] = []
        self._dropping = False

    def feed(self, event: evdev.InputEvent) -> bool:
        """Take one event; True when it completed a frame (a ``SYN_REPORT``)."""
        kind = event.type
        if kind == ecodes.EV_SYN:
            if event.code == ecodes.SYN_DROPPED:
                self._dropping = True
                self._clear_pending()
                return False
            if event.code != ecodes.SYN_REPORT:
                return False
            if self._dropping:
                self._dropping = False
                self.needs_resync = True
                self._clear_pending()
                return False
            for code, value in self._pending_abs.items():
                if code in self.ranges:
                    self.values[code] = value
            for code, down in self._pending_keys.items():
                if code in self.buttons:
                    (self.pressed.add if down else self.pressed.discard)(code)
            self.rel.extend(self._pending_rel)
            self._clear_pending()
            self.t_kernel = event.timestamp()
            return True
        if self._dropping:
            return False
        if kind == ecodes.EV_ABS:
            self._pending_abs[event.code] = event.value
        elif kind == ecodes.EV_KEY:
            self._pending_keys[event.code] = event.value != 0  # 2 is autorepeat: still down
        elif kind == ecodes.EV_REL:
            self._pending_rel.append((event.code, event.value))
        return False

    def resync(self, values: dict[int, int], pressed: Iterable[int]) -> None:
        """Take the device's state after a ``SYN_DROPPED`` (steps in the gap are lost)."""
        self.values.update({c: v for c, v in values.items() if c in self.ranges})
        self.pressed = set(pressed) & set(self.buttons)
        self.needs_resync = False

    def take_rel(self, code: int) -> list[int]:
        """The committed steps of relative axis ``code``, oldest first (and forget them)."""
        out = [v for c, v in self.rel if c == code]
        self.rel = [(c, v) for c, v in self.rel if c != code]
        return out

    def centered(self, code: int, invert: bool) -> float:
        """Axis ``code`` in [-1, 1] (0 when the device has no such axis)."""
        axis = self.ranges.get(code)
        if axis is None:
            return 0.0
        value = scale_centered(self.values[code], axis)
        return -value if invert and value else value

    def unit(self, code: int, invert: bool) -> float | None:
        """Axis ``code`` in [0, 1] (None when the device has no such axis)."""
        axis = self.ranges.get(code)
        if axis is None:
            return None
        value = scale_unit(self.values[code], axis)
        return 1.0 - value if invert else value

    def button(self, index: int) -> bool:
        """Is the device's ``index``-th button (in code order) held?"""
        return 0 <= index < len(self.buttons) and self.buttons[index] in self.pressed

    def _clear_pending(self) -> None:
        self._pending_abs.clear()
        self._pending_keys.clear()
        self._pending_rel.clear()


@dataclass
class AttachedDevice:
    """A device serving a role: its identity, decoder and mapping."""

    key: str
    role: Role
    decoder: DeviceDecoder
    mapping: GamepadMapping
    encoder: EncoderProfile | None = None
    path: str = ""
    #: The clock the device stamps its events on (None: the participant's ``now_kernel``).
    now_kernel: Callable[[], float] | None = None


def _loop_time(now_loop: float, now_kernel: float, t_kernel: float, speed: float) -> float:
    """A kernel event time on the loop's clock: now, less the event's age (never later than now)."""
    return now_loop - max(0.0, now_kernel - t_kernel) * speed


class ServerParticipant:
    """One participant's input from a stick and a dial: decoded, composed, fed to the hub.

    Not thread-safe: one reader thread calls it. ``now_loop`` is the loop's
    clock, ``now_kernel`` the clock the devices' events are stamped on
    (``time.monotonic`` for ``CLOCK_MONOTONIC``), ``speed`` how much faster
    the loop's clock runs than the kernel's.
    """

    def __init__(
        self,
        hub: InputHub,
        now_loop: Callable[[], float],
        now_kernel: Callable[[], float] = time.monotonic,
        *,
        speed: float = 1.0,
    ) -> None:
        self.hub = hub
        self._now_loop = now_loop
        self._now_kernel = now_kernel
        self._speed = speed
        self.devices: dict[Role, AttachedDevice] = {}
        #: Roles once served: each is required from then on.
        self.required: set[Role] = set()
        #: Roles whose device was lost, with its key, until it is back.
        self.missing: dict[Role, str] = {}
        self._encoder: EncoderDial | None = None
        self._alpha_no_dial = hub.dial_status().alpha
        self._epoch = 0
        self.last_publish_loop_t = -float("inf")
        hub.connect(SERVER_CLIENT)

    # --- devices ---------------------------------------------------------------------

    def attach(self, device: AttachedDevice) -> None:
        """``device`` serves its role from now on (replacing what served it)."""
        self.devices[device.role] = device
        self.required.add(device.role)
        self.missing.pop(device.role, None)
        if device.role == "dial" and device.encoder is not None:
            start = self.hub.dial_status().alpha if self._encoder is None else self._encoder.alpha
            self._encoder = EncoderDial(
                device.encoder.steps_full_range, modulus=device.encoder.modulus, alpha=start
            )
        log.info("server input: %s serves as the %s", device.key, device.role)

    def detach(self, role: Role, reason: str) -> None:
        """The device serving ``role`` is gone: the input is dropped until it is back."""
        device = self.devices.pop(role, None)
        if device is None:
            return
        self.missing[role] = device.key
        self.hub.drop_input(SERVER_CLIENT)
        log.warning("server input: the %s %s is gone (%s); the arm stops", role, device.key, reason)

    @property
    def complete(self) -> bool:
        """Is every required device there (and a stick among them)?"""
        return "stick" in self.devices and not self.missing

    # --- input -----------------------------------------------------------------------

    def feed(self, role: Role, events: Iterable[evdev.InputEvent]) -> bool:
        """Decode ``role``'s events; publish when a frame completed. True if published."""
        device = self.devices.get(role)
        if device is None:
            return False
        self._sync_epoch()
        framed = False
        for event in events:
            framed = device.decoder.feed(event) or framed
        if not framed:
            return False
        if role == "dial" and self._encoder is not None:
            for steps in device.decoder.take_rel(ecodes.REL_DIAL):
                self._encoder.report(steps)
        t_kernel = device.decoder.t_kernel
        assert t_kernel is not None
        now_kernel = device.now_kernel or self._now_kernel
        return self._publish(_loop_time(self._now_loop(), now_kernel(), t_kernel, self._speed))

    def refresh(self) -> bool:
        """Restamp the input now (the devices are still there); True if published."""
        self._sync_epoch()
        return self._publish(self._now_loop())

    def refresh_if_idle(self, idle_s: float) -> bool:
        """``refresh`` when nothing was published for ``idle_s`` (loop clock s)."""
        if self._now_loop() - self.last_publish_loop_t < idle_s:
            return False
        return self.refresh()

    def fields(self) -> dict[str, Any] | None:
        """The input message for the hub, or None while a required device is missing."""
        if not self.complete:
            return None
        stick = self.devices["stick"]
        m, d = stick.mapping, stick.decoder
        out: dict[str, Any] = {
            "x": d.centered(m.x_axis, m.invert_x),
            "y": d.centered(m.y_axis, m.invert_y),
            "twist": d.centered(m.twist_axis, m.invert_twist),
            "grasp": d.button(m.grasp_button),
        }
        dial = self.devices.get("dial")
        absolute: float | None = None
        if dial is not None and self._encoder is None:
            code = dial.mapping.dial_axis
            if code is None or code not in dial.decoder.ranges:
                code = min(dial.decoder.ranges, default=None)  # its first axis
            if code is not None:
                absolute = dial.decoder.unit(code, dial.mapping.invert_dial)
        elif dial is None and m.dial_axis is not None:
            absolute = d.unit(m.dial_axis, m.invert_dial)
        if absolute is not None:
            out.update(alpha=absolute, dial="absolute")
        else:
            alpha = self._encoder.alpha if self._encoder is not None else self._alpha_no_dial
            out.update(alpha=alpha, dial="relative", dial_epoch=self._epoch)
        return out

    def _sync_epoch(self) -> None:
        """A relative dial follows the hub's newest reset (a trial was armed)."""
        status = self.hub.dial_status()
        if status.epoch > self._epoch:
            self._epoch = status.epoch
            self._alpha_no_dial = status.alpha
            if self._encoder is not None:
                self._encoder.set(status.alpha)

    def _publish(self, t_read: float) -> bool:
        fields = self.fields()
        if fields is None:
            return False
        try:
            self.hub.put(SERVER_CLIENT, fields, t_read=t_read)
        except NotDriverError:
            # A page holds the lease (the panel shows who drives); a free lease is taken.
            if self.hub.driver is not None or not self.hub.claim(SERVER_CLIENT):
                return False
            self.hub.put(SERVER_CLIENT, fields, t_read=t_read)
        self.last_publish_loop_t = self._now_loop()
        return True


def _default_mapping(role: Role) -> GamepadMapping:
    return DEFAULT_STICK_MAPPING if role == "stick" else DEFAULT_DIAL_MAPPING


def _set_monotonic_clock(device: evdev.InputDevice) -> bool:
    """Ask the kernel to stamp ``device``'s events on ``CLOCK_MONOTONIC``; did it agree?"""
    try:
        fcntl.ioctl(device.fd, _EVIOCSCLOCKID, struct.pack("i", time.CLOCK_MONOTONIC))
    except OSError:
        return False
    return True


def decoder_for(device: evdev.InputDevice) -> DeviceDecoder:
    """A decoder with ``device``'s axes, buttons and their values now."""
    ranges: dict[int, AxisRange] = {}
    values: dict[int, int] = {}
    for code, info in _abs_infos(device):
        with contextlib.suppress(ValueError):
            ranges[code] = AxisRange(info.min, info.max, info.flat)
            values[code] = info.value
    buttons = device.capabilities().get(ecodes.EV_KEY, [])
    return DeviceDecoder(ranges, values, buttons, device.active_keys())


def device_values(device: evdev.InputDevice, decoder: DeviceDecoder) -> dict[int, int]:
    """``device``'s absolute axes now (for a resync)."""
    return {code: device.absinfo(code).value for code in decoder.ranges}


class ServerDevices:
    """The reader and rescan threads around a ``ServerParticipant`` (``--input server``).

    ``mapping_for(key)`` returns the saved mapping of a device, or None.
    ``dial_steps`` overrides every encoder's steps for alpha's full range.
    """

    def __init__(
        self,
        hub: InputHub,
        now_loop: Callable[[], float],
        *,
        mapping_for: Callable[[str], GamepadMapping | None] = lambda key: None,
        speed: float = 1.0,
        dial_steps: int | None = None,
        input_dir: str = INPUT_DIR,
    ) -> None:
        self.participant = ServerParticipant(hub, now_loop, time.monotonic, speed=speed)
        self._mapping_for = mapping_for
        self._dial_steps = dial_steps
        self._input_dir = input_dir
        self._new: queue.SimpleQueue[tuple[AttachedDevice, evdev.InputDevice]] = queue.SimpleQueue()
        self._open: dict[str, tuple[AttachedDevice, evdev.InputDevice]] = {}  # by path
        #: Nodes looked at (opened, or of no use), by path: their identity when looked at.
        self._seen: dict[str, tuple[int, int]] = {}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._unreadable: list[str] = []
        #: What the panel shows (replaced whole by the reader thread, read from any thread):
        #: the devices serving, those unplugged by role, and nodes this user may not read.
        self.status: dict[str, Any] = {"devices": [], "missing": {}, "unreadable": []}

    def start(self) -> ServerDevices:
        """Start the rescan and reader threads."""
        for name, target in (("soalab-evdev-rescan", self._rescan), ("soalab-evdev", self._read)):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop both threads and close the devices."""
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout_s)
        self.participant.hub.disconnect(SERVER_CLIENT)
        for _, device in self._open.values():
            with contextlib.suppress(OSError):
                device.close()

    # --- rescan thread ---------------------------------------------------------------

    def _rescan(self) -> None:
        while not self._stop.is_set():
            try:
                self.scan_once()
            except Exception:
                log.exception("server input: rescan failed; trying again")
            self._stop.wait(RESCAN_S)

    def scan_once(self) -> None:
        """Open each new device that can serve a free role and hand it to the reader."""
        nodes = {p: _node_identity(p) for p in glob.glob(os.path.join(self._input_dir, "event*"))}
        # A node gone, or made again (unplugged and plugged in between two scans), is new.
        self._seen = {p: n for p, n in self._seen.items() if nodes.get(p) == n}
        unreadable = sorted(p for p in nodes if not os.access(p, os.R_OK))
        attached_now = [a for a, _ in list(self._open.values())]
        for attached in attached_now:  # a mapping saved in the panel applies at once
            mapping = self._mapping_for(attached.key) or _default_mapping(attached.role)
            if mapping != attached.mapping:
                attached.mapping = mapping  # one reference: the reader sees old or new
                log.info("server input: %s uses its saved mapping now", attached.key)
        taken = {a.role for a in attached_now}
        for path in sorted(set(nodes) - set(self._seen) - set(unreadable)):
            try:
                device = evdev.InputDevice(path)
            except OSError:
                continue  # gone, or not ours to read: looked at again next time
            role = classify(device.capabilities())
            if role is None or role in taken:  # a second stick is looked at again later
                if role is None:
                    self._seen[path] = nodes[path]
                device.close()
                continue
            self._seen[path] = nodes[path]
            key = device_key(device.name, device.info.vendor, device.info.product)
            mapping = self._mapping_for(key) or _default_mapping(role)
            encoder = None
            if role == "dial" and ecodes.REL_DIAL in device.capabilities().get(ecodes.EV_REL, []):
                encoder = ENCODERS.get((device.info.vendor, device.info.product), DEFAULT_ENCODER)
                if self._dial_steps is not None:
                    encoder = EncoderProfile(self._dial_steps, encoder.modulus)
            now_kernel = time.monotonic
            if not _set_monotonic_clock(device):
                log.warning("server input: %s stamps events on the wall clock", key)
                now_kernel = time.time
            attached = AttachedDevice(
                key, role, decoder_for(device), mapping, encoder, path, now_kernel
            )
            taken.add(role)
            self._new.put((attached, device))
        self._unreadable = unreadable

    # --- reader thread ---------------------------------------------------------------

    def _read(self) -> None:
        participant = self.participant
        while not self._stop.is_set():
            while True:
                try:
                    attached, device = self._new.get_nowait()
                except queue.Empty:
                    break
                self._open[attached.path] = (attached, device)
                participant.attach(attached)
            fds = {device.fd: (a, device) for a, device in self._open.values()}
            if fds:
                readable, _, _ = select.select(list(fds), [], [], REFRESH_S)
            else:
                self._stop.wait(REFRESH_S)
                readable = []
            published = False
            for fd in readable:
                attached, device = fds[fd]
                try:
                    events = list(device.read())
                except BlockingIOError:
                    continue
                except OSError as exc:  # unplugged: ENODEV
                    self._lose(attached, device, errno.errorcode.get(exc.errno or 0, str(exc)))
                    continue
                published = participant.feed(attached.role, events) or published
                if attached.decoder.needs_resync:
                    attached.decoder.resync(
                        device_values(device, attached.decoder), device.active_keys()
                    )
            if not published:
                participant.refresh_if_idle(REFRESH_S)
            self._update_status()

    def live(self) -> list[dict[str, Any]]:
        """The devices serving now: role, key, mapping, axes and buttons with live values.

        Safe from any thread: it reads the reader's newest values, which it
        replaces and never leaves half-written.
        """
        out = []
        for attached, _ in list(self._open.values()):
            d = attached.decoder
            out.append(
                {
                    "role": attached.role,
                    "key": attached.key,
                    "path": attached.path,
                    "mapping": attached.mapping.model_dump(),
                    "axes": [
                        {
                            "code": code,
                            "name": _name(ecodes.ABS, code),
                            "value": d.values.get(code),
                            "min": r.minimum,
                            "max": r.maximum,
                            "flat": r.flat,
                        }
                        for code, r in sorted(d.ranges.items())
                    ],
                    "buttons": [
                        {"index": i, "name": _name(ecodes.BTN, c), "pressed": c in d.pressed}
                        for i, c in enumerate(list(d.buttons))
                    ],
                }
            )
        return out

    def _lose(self, attached: AttachedDevice, device: evdev.InputDevice, reason: str) -> None:
        self._open.pop(attached.path, None)
        with contextlib.suppress(OSError):
            device.close()
        self.participant.detach(attached.role, reason)

    def _update_status(self) -> None:
        p = self.participant
        devices = [{"role": a.role, "key": a.key, "path": a.path} for a, _ in self._open.values()]
        status = {"devices": devices, "missing": dict(p.missing), "unreadable": self._unreadable}
        if status != self.status:
            self.status = status


# --- `soalab devices` ----------------------------------------------------------------


@dataclass
class DeviceListing:
    """What ``soalab devices`` shows: readable devices, and why others are not."""

    devices: list[dict[str, Any]] = field(default_factory=list)
    unreadable: list[str] = field(default_factory=list)
    problem: str | None = None


def describe(device: evdev.InputDevice) -> dict[str, Any]:
    """One device: name, ids, mapping key, role, axes with ranges and values, buttons held."""
    caps = device.capabilities()
    pressed = set(device.active_keys())
    keys = sorted(device.capabilities().get(ecodes.EV_KEY, []))
    return {
        "path": device.path,
        "name": device.name,
        "vendor": f"{device.info.vendor:04x}",
        "product": f"{device.info.product:04x}",
        "key": device_key(device.name, device.info.vendor, device.info.product),
        "role": classify(device.capabilities()),
        "axes": [
            {
                "code": code,
                "name": _name(ecodes.ABS, code),
                "value": info.value,
                "min": info.min,
                "max": info.max,
                "flat": info.flat,
            }
            for code, info in _abs_infos(device)
        ],
        "relative": [_name(ecodes.REL, c) for c in caps.get(ecodes.EV_REL, [])],
        "buttons": [
            {
                "index": i,
                "name": _name(ecodes.BTN, c) or _name(ecodes.KEY, c),
                "pressed": c in pressed,
            }
            for i, c in enumerate(keys)
        ],
    }


#: Names that mark where a range of buttons begins, not what a button is.
_RANGE_NAMES = frozenset(
    ("BTN_MISC", "BTN_MOUSE", "BTN_JOYSTICK", "BTN_GAMEPAD", "BTN_DIGI", "BTN_WHEEL")
)


def _name(table: dict[int, Any], code: int) -> str:
    """A code's name (``BTN_TRIGGER``, not its range's ``BTN_JOYSTICK``)."""
    name = table.get(code, str(code))
    if isinstance(name, str):
        return name
    return str(next((n for n in name if n not in _RANGE_NAMES), name[0]))


def _abs_infos(device: evdev.InputDevice) -> list[tuple[int, evdev.AbsInfo]]:
    """``device``'s absolute axes with their ranges and values now, in code order."""
    codes: list[int] = device.capabilities(absinfo=False).get(ecodes.EV_ABS, [])
    return [(code, device.absinfo(code)) for code in sorted(codes)]


def list_input_devices(
    input_dir: str = INPUT_DIR,
    open_device: Callable[[str], evdev.InputDevice] = evdev.InputDevice,
) -> DeviceListing:
    """Every input device this user can read, and a reason when there is none."""
    listing = DeviceListing()
    if not os.path.isdir(input_dir):
        listing.problem = (
            f"there is no {input_dir}: this machine has no input devices (in a container, "
            "pass the device in, e.g. docker run --device /dev/input/event5)"
        )
        return listing
    for path in sorted(glob.glob(os.path.join(input_dir, "event*")), key=_event_number):
        try:
            device = open_device(path)
        except PermissionError:
            listing.unreadable.append(path)
            continue
        except OSError:
            continue
        try:
            listing.devices.append(describe(device))
        finally:
            device.close()
    if not listing.devices:
        if listing.unreadable:
            listing.problem = (
                f"{len(listing.unreadable)} input device(s) exist but this user "
                f"(uid {os.getuid()}) may not read them: install the udev rule from README "
                '("Input devices on the server": by vendor and product id), then plug the '
                "stick and dial in again"
            )
        else:
            listing.problem = f"no input devices in {input_dir}: plug the stick and dial in"
    return listing


def _node_identity(path: str) -> tuple[int, int]:
    """A device node's (device number, inode): a node made again for a replug differs."""
    try:
        st = os.stat(path)
    except OSError:
        return (-1, -1)
    return (st.st_rdev, st.st_ino)


def _event_number(path: str) -> int:
    digits = "".join(ch for ch in os.path.basename(path) if ch.isdigit())
    return int(digits) if digits else -1
