"""Driving helpers shared by the twin's tests."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from sim import tasks
from sim.twin import Twin

FloatArray = npt.NDArray[np.float64]


def angle_deg(quat_a: FloatArray, quat_b: FloatArray) -> float:
    """Angle (deg) of the rotation between two unit quaternions (w, x, y, z)."""
    c = min(1.0, abs(float(np.dot(quat_a, quat_b))))
    return float(np.degrees(2.0 * np.arccos(c)))


def joint_room(twin: Twin) -> float:
    """Smallest distance (rad) of a measured arm joint to its model limit."""
    q = twin.joint_positions()
    rng = twin.controller.joint_range
    return float(np.min(np.minimum(q - rng[:, 0], rng[:, 1] - q)))


@dataclass
class DriveLog:
    """What happened while driving the TCP somewhere."""

    final_error_m: float
    min_joint_room_rad: float
    max_rotation_deg: float
    min_scale: float
    max_line_deviation_m: float
    time_s: float


def drive_to(
    twin: Twin,
    goal: FloatArray,
    *,
    speed: float = 0.1,
    dt: float = 0.002,
    tol: float = 1e-4,
    timeout_s: float = 15.0,
) -> DriveLog:
    """Drive the TCP along the straight line to ``goal`` (closed loop on position)."""
    start = twin.tcp_position()
    line = goal - start
    line_len = float(np.linalg.norm(line))
    u = line / line_len if line_len > 0 else np.zeros(3)
    log = DriveLog(np.inf, np.inf, 0.0, 1.0, 0.0, 0.0)
    t0 = twin.time
    while twin.time - t0 < timeout_s:
        p = twin.tcp_position()
        err = goal - p
        dist = float(np.linalg.norm(err))
        rel = p - start
        log.max_line_deviation_m = max(
            log.max_line_deviation_m, float(np.linalg.norm(rel - (rel @ u) * u))
        )
        if dist < tol:
            break
        v = err / dist * min(speed, 4.0 * dist)
        twin.step(v, dt)
        log.min_joint_room_rad = min(log.min_joint_room_rad, joint_room(twin))
        log.max_rotation_deg = max(
            log.max_rotation_deg, angle_deg(twin.tcp_quaternion(), tasks.START_TCP_QUATERNION)
        )
        log.min_scale = min(log.min_scale, twin.controller.last_scale)
    log.final_error_m = float(np.linalg.norm(goal - twin.tcp_position()))
    log.time_s = twin.time - t0
    return log


def run_grasp(twin: Twin, *, dt: float = 0.01, timeout_s: float = 10.0) -> float:
    """Start the grasp action and step until it finishes; returns the smallest joint room (rad)."""
    assert twin.start_grasp()
    room = np.inf
    t0 = twin.time
    while twin.grasp_phase.running:
        assert twin.time - t0 < timeout_s, f"grasp stuck in {twin.grasp_phase}"
        twin.step(np.zeros(3), dt)
        room = min(room, joint_room(twin))
    return float(room)
