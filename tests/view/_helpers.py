"""Frames and probes shared by the view's tests."""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np
import numpy.typing as npt

from backend.view.frame import ViewFrame, frame_from_twin
from backend.view.probe import ViserProbe, created_nodes
from sim.twin import Twin

HOST = "127.0.0.1"
Message = dict[str, Any]


def make_frame(
    twin: Twin,
    *,
    alpha: float = 0.5,
    show_alpha: bool = True,
    p_goal: npt.ArrayLike | None = (0.79, 0.10, 0.10),
    a_user: npt.ArrayLike = (0.0, 0.0, 0.0),
    a_robot: npt.ArrayLike = (0.0, 0.0, 0.0),
    a_out: npt.ArrayLike = (0.0, 0.0, 0.0),
) -> ViewFrame:
    """A frame of ``twin`` now with the given alpha and command vectors (m/s)."""
    f = frame_from_twin(twin, None, p_goal, show_alpha)
    return ViewFrame(
        model=f.model,
        xpos=f.xpos,
        xquat=f.xquat,
        alpha=alpha,
        show_alpha=show_alpha,
        p_tcp=f.p_tcp,
        p_goal=f.p_goal,
        a_user=np.asarray(a_user, dtype=float),
        a_robot=np.asarray(a_robot, dtype=float),
        a_out=np.asarray(a_out, dtype=float),
    )


def browser_state(port: int, *, with_arrays: bool = False) -> list[Message]:
    """Everything a browser opening the viser server on ``port`` now is sent (the replay)."""
    with ViserProbe(HOST, port, with_arrays=with_arrays) as probe:
        return probe.initial_state()


def browser_nodes(port: int, *, with_arrays: bool = False) -> dict[str, Message]:
    """The scene nodes a browser opening the server on ``port`` now has, by name."""
    return created_nodes(browser_state(port, with_arrays=with_arrays))


def last(messages: list[Message], kind: str, **match: Any) -> Message:
    """The last message of type ``kind`` whose fields equal ``match``."""
    found = [
        m for m in messages if m["type"] == kind and all(m.get(k) == v for k, v in match.items())
    ]
    assert found, f"no {kind} matching {match}"
    return found[-1]


def pose_of(messages: list[Message], name: str) -> tuple[np.ndarray, np.ndarray]:
    """The pose (position, wxyz) of node ``name`` in its parent, as ``messages`` leave it."""
    position, wxyz = np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])  # viser's defaults
    for m in messages:
        if m.get("name") != name:
            continue
        if m["type"] == "SetPositionMessage":
            position = np.asarray(m["position"], dtype=float)
        elif m["type"] == "SetOrientationMessage":
            wxyz = np.asarray(m["wxyz"], dtype=float)
    return position, wxyz


def close(a: object, b: object, tol: float = 1e-6) -> bool:
    """Whether two numeric sequences are equal within ``tol``."""
    return bool(np.allclose(np.asarray(a, dtype=float), np.asarray(b, dtype=float), atol=tol))


def wait_until(predicate: Callable[[], object], timeout: float = 10.0, poll: float = 0.02) -> bool:
    """Poll ``predicate`` until it is truthy or ``timeout`` s pass; its last value, as a bool."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll)
    return bool(predicate())


def monitor_state(content: str) -> tuple[bool, float, str]:
    """(visible, bar value 0..100, percentage text) of the participant monitor's HTML."""
    visible = re.search(r'data-testid="alpha-monitor" data-visible="(true|false)"', content)
    assert visible, "no alpha monitor in the HTML"
    width = re.search(r'data-testid="alpha-fill" style="width: ([0-9.]+)%"', content)
    text = re.search(r'data-testid="alpha-percent">([^<]*)<', content)
    return (
        visible.group(1) == "true",
        float(width.group(1)) if width else 0.0,
        text.group(1) if text else "",
    )


def alpha_bar(messages: list[Message]) -> tuple[bool, float, str]:
    """(visible, bar value 0..100, text) of the participant's alpha monitor in ``messages``."""
    monitors = [
        m
        for m in messages
        if m["type"] == "GuiHtmlMessage" and "soalab-monitor" in m["props"]["content"]
    ]
    assert len(monitors) == 1, "one alpha monitor"
    monitor = monitors[0]
    content = str(monitor["props"]["content"])
    for m in messages:
        if m["type"] == "GuiUpdateMessage" and m["uuid"] == monitor["uuid"]:
            content = str(m["updates"].get("content", content))
    return monitor_state(content)


def world_pose(model: Any, messages: list[Message], body: str) -> tuple[np.ndarray, np.ndarray]:
    """World pose (position, wxyz) of ``body`` re-composed from the relative poses sent."""
    path = []
    b = model.body(body).id
    while b:
        path.append(b)
        b = int(model.body_parentid[b])
    pos, quat = np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])
    node = "/twin"
    for b in reversed(path):
        name = model.body(b).name.replace("/", ".")
        node = f"/twin/{name}" if int(model.body_parentid[b]) == 0 else f"{node}/{name}"
        p, q = pose_of(messages, node)
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, quat)
        pos = pos + rot.reshape(3, 3) @ p
        out = np.zeros(4)
        mujoco.mju_mulQuat(out, quat, q)
        quat = out
    return pos, quat
