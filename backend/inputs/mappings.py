"""Saved joystick mappings, one per ``gamepad.id`` and operating system.

Browsers report the same joystick differently per OS (the Logitech Extreme 3D
Pro's twist is axis 2 on Linux, 5 on Windows), so a mapping is keyed by both.
Mappings live in one JSON file in the data folder, replaced atomically on save.
"""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

from backend.api.schemas import GamepadMapping


class GamepadMappings:
    """The mapping file: read at start, rewritten whole (atomically) on every save."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._lock = threading.Lock()
        self._items: dict[tuple[str, str], GamepadMapping] = {}
        if path.exists():
            for item in json.loads(path.read_text(encoding="utf-8")):
                mapping = GamepadMapping.model_validate(item)
                self._items[(mapping.gamepad_id, mapping.os)] = mapping

    def all(self) -> list[GamepadMapping]:
        """Every saved mapping."""
        with self._lock:
            return list(self._items.values())

    def get(self, gamepad_id: str, os_name: str) -> GamepadMapping | None:
        """The saved mapping of one joystick on one OS, if any."""
        with self._lock:
            return self._items.get((gamepad_id, os_name))

    def save(self, mapping: GamepadMapping) -> None:
        """Save ``mapping``, replacing the one for the same joystick and OS."""
        with self._lock:
            self._items[(mapping.gamepad_id, mapping.os)] = mapping
            tmp = self.path.with_suffix(".tmp")
            payload = [m.model_dump() for m in self._items.values()]
            tmp.write_text(json.dumps(payload, indent=2), encoding="utf-8")
            with tmp.open("rb") as f:
                os.fsync(f.fileno())
            tmp.replace(self.path)
