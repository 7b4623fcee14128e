"""A minimal viser client: connects to a display's websocket as a browser does and
decodes what the server sends, to check what a participant's browser receives
(tests) and to load the servers like a real viewer would (benchmark).

Wire format (viser 1.x, ``viser.infra._infra._message_producer``): each websocket
message is ``[u64 inner size][u64 compressed size][zstd(msgpack({"messages": [...],
...}))][padding][binary buffers, each 8-byte aligned]``; numpy arrays in a
message are placeholders ``{"__binary_index": i, "dtype": "<f4"}`` into the buffers.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator
from typing import Any

import msgspec
import numpy as np
import viser
import zstandard
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

log = logging.getLogger(__name__)

Message = dict[str, Any]


def _resolve(obj: Any, buffers: list[np.ndarray]) -> Any:
    if isinstance(obj, dict):
        if "__binary_index" in obj and "dtype" in obj:
            return buffers[obj["__binary_index"]]
        return {k: _resolve(v, buffers) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_resolve(v, buffers) for v in obj]
    return obj


def decode_window(payload: bytes, *, with_arrays: bool = True) -> list[Message]:
    """The messages in one websocket message from a viser server (arrays as numpy views)."""
    inner_size = int.from_bytes(payload[0:8], "little")
    compressed_size = int.from_bytes(payload[8:16], "little")
    end = 16 + compressed_size
    inner = zstandard.ZstdDecompressor().decompress(payload[16:end], max_output_size=inner_size)
    window = msgspec.msgpack.decode(inner)
    messages: list[Message] = list(window["messages"])
    if not with_arrays:
        return messages
    buffers: list[np.ndarray] = []
    offset = end
    placeholders: dict[int, str] = {}
    for m in messages:
        _collect_dtypes(m, placeholders)
    for i, length in enumerate(window.get("binaryBufferLengths", ())):
        offset += (8 - offset % 8) % 8
        dtype = np.dtype(placeholders.get(i, "u1"))
        buffers.append(
            np.frombuffer(payload, dtype=dtype, count=length // dtype.itemsize, offset=offset)
        )
        offset += length
    return [_resolve(m, buffers) for m in messages]


def _collect_dtypes(obj: Any, out: dict[int, str]) -> None:
    if isinstance(obj, dict):
        if "__binary_index" in obj and "dtype" in obj:
            out[int(obj["__binary_index"])] = str(obj["dtype"])
            return
        for v in obj.values():
            _collect_dtypes(v, out)
    elif isinstance(obj, list):
        for v in obj:
            _collect_dtypes(v, out)


class ViserProbe:
    """A websocket connection to a viser server at ``host:port`` that reads like a browser.

    Use :meth:`initial_state` for everything a new browser is sent on connecting
    (up to viser's end-of-replay marker), then :meth:`read_for` for what follows.
    ``with_arrays=False`` skips decoding the binary buffers (meshes).
    """

    def __init__(
        self, host: str, port: int, *, timeout: float = 10.0, with_arrays: bool = True
    ) -> None:
        self.with_arrays = with_arrays
        self._ws: ClientConnection = connect(
            f"ws://{host}:{port}",
            subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
            compression=None,
            max_size=None,
            open_timeout=timeout,
            proxy=None,
        )
        self._replayed = False

    def _recv(self, timeout: float | None) -> list[Message] | None:
        try:
            raw = self._ws.recv(timeout=timeout)
        except TimeoutError:
            return None
        assert isinstance(raw, bytes), "viser sends binary messages"
        return decode_window(raw, with_arrays=self.with_arrays)

    def initial_state(self, timeout: float = 10.0) -> list[Message]:
        """Every message of the connect-time replay, in order (ends at ``ReplayDoneMessage``)."""
        if self._replayed:
            raise RuntimeError("the replay was already read")
        out: list[Message] = []
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no end of replay within {timeout} s ({len(out)} messages)")
            window = self._recv(left)
            if window is None:
                continue
            for m in window:
                if m["type"] == "ReplayDoneMessage":
                    self._replayed = True
                    return out
                out.append(m)

    def read_for(self, seconds: float) -> list[Message]:
        """Every message received during the next ``seconds``."""
        out: list[Message] = []
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            window = self._recv(left)
            if window is not None:
                out.extend(window)
        return out

    def drain(self, stop: threading.Event) -> int:
        """Receive (not decoding) until ``stop`` is set or the server closes; returns bytes read."""
        total = 0
        while not stop.is_set():
            try:
                raw = self._ws.recv(timeout=0.1)
            except TimeoutError:
                continue
            except ConnectionClosed:
                break
            total += len(raw)
        return total

    def send_camera(
        self,
        position: tuple[float, float, float] = (-0.5, 0.0, 1.0),
        look_at: tuple[float, float, float] = (0.6, 0.0, 0.1),
    ) -> None:
        """Report a camera as a browser does; viser counts a client as connected (and
        calls ``on_client_connect``) from its first camera report on."""
        message = {
            "type": "ViewerCameraMessage",
            "wxyz": (1.0, 0.0, 0.0, 0.0),
            "position": position,
            "fov": 0.87,
            "near": 0.01,
            "far": 100.0,
            "image_height": 720,
            "image_width": 1280,
            "look_at": look_at,
            "up_direction": (0.0, 0.0, 1.0),
        }
        self._ws.send(msgspec.msgpack.encode(message))

    def close(self) -> None:
        """Close the connection."""
        self._ws.close()

    def __enter__(self) -> ViserProbe:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def node_messages(messages: list[Message], name: str) -> Iterator[Message]:
    """The messages about scene node ``name``."""
    return (m for m in messages if m.get("name") == name)


def created_nodes(messages: list[Message]) -> dict[str, Message]:
    """Scene nodes created (and not removed since) in ``messages``, by name."""
    nodes: dict[str, Message] = {}
    for m in messages:
        kind = m["type"]
        name = m.get("name")
        if name is None:
            continue
        if kind == "RemoveSceneNodeMessage":
            nodes.pop(name, None)
        elif "props" in m and kind.endswith("Message") and not kind.startswith("Set"):
            nodes[name] = m
    return nodes
