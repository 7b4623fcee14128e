"""Safety limits on the commanded TCP velocity, as pure clamp functions.

Each function takes a candidate command ``v_ee_base`` (m/s, base frame, shape
(3,)) and returns the command that may be sent, with a flag saying whether the
limit changed it; the control loop records every flag in the tick's sample.
Limits only ever reduce motion: none of them can make the arm go faster or
leave the workspace.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Workspace:
    """An axis-aligned box the TCP must stay in (m, base frame)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def __post_init__(self) -> None:
        if len(self.lo) != 3 or len(self.hi) != 3:
            raise ValueError(f"workspace bounds must be 3-vectors, got lo={self.lo}, hi={self.hi}")
        for axis, (a, b) in enumerate(zip(self.lo, self.hi, strict=True)):
            if not (math.isfinite(a) and math.isfinite(b) and a < b):
                raise ValueError(
                    f"workspace axis {'xyz'[axis]}: need finite lo < hi, got lo={a}, hi={b}"
                )

    def contains(self, p: npt.ArrayLike, *, tol: float = 0.0) -> bool:
        """Whether ``p`` (m, base frame) lies inside the box, widened by ``tol`` (m)."""
        point = np.asarray(p, dtype=float).reshape(3).tolist()
        return all(
            lo - tol <= c <= hi + tol for c, lo, hi in zip(point, self.lo, self.hi, strict=True)
        )


def clamp_speed3(v: Vec3, v_max: float) -> tuple[Vec3, bool]:
    """``clamp_speed`` on plain floats."""
    x, y, z = v
    speed = math.sqrt(x * x + y * y + z * z)
    if not math.isfinite(speed):
        return (0.0, 0.0, 0.0), True
    if speed <= v_max:
        return v, False
    scale = v_max / speed
    return (x * scale, y * scale, z * scale), True


def clamp_to_workspace3(v: Vec3, p: Vec3, workspace: Workspace, dt: float) -> tuple[Vec3, bool]:
    """``clamp_to_workspace`` on plain floats."""
    out = list(v)
    limited = False
    lo, hi = workspace.lo, workspace.hi
    for i in range(3):
        vi = out[i]
        if vi > 0.0:
            room = hi[i] - p[i]
            if vi * dt > room:
                out[i] = max(0.0, room / dt)
                limited = True
        elif vi < 0.0:
            room = p[i] - lo[i]
            if -vi * dt > room:
                out[i] = -max(0.0, room / dt)
                limited = True
    if not limited:
        return v, False
    return (out[0], out[1], out[2]), True


def clamp_speed(v_ee_base: npt.ArrayLike, v_max: float) -> tuple[FloatArray, bool]:
    """Scale ``v_ee_base`` (m/s) down so that its norm is at most ``v_max`` (m/s).

    The direction is kept. Non-finite input becomes zero (and counts as limited):
    the arm never moves on invalid numbers.
    """
    v = np.asarray(v_ee_base, dtype=float).reshape(3).tolist()
    out, limited = clamp_speed3((v[0], v[1], v[2]), v_max)
    return np.array(out), limited


def clamp_to_workspace(
    v_ee_base: npt.ArrayLike, p_ee_base: npt.ArrayLike, workspace: Workspace, dt: float
) -> tuple[FloatArray, bool]:
    """Remove the part of ``v_ee_base`` that would take the TCP out of ``workspace``.

    Per axis: if moving for ``dt`` seconds from ``p_ee_base`` would cross a face
    of the box, that component is reduced so the TCP stops on the face (or set
    to zero when the TCP is already on or past it). Motion back into the box is
    always allowed, so the arm can never be trapped outside it.
    """
    v = np.asarray(v_ee_base, dtype=float).reshape(3).tolist()
    p = np.asarray(p_ee_base, dtype=float).reshape(3).tolist()
    out, limited = clamp_to_workspace3((v[0], v[1], v[2]), (p[0], p[1], p[2]), workspace, dt)
    return np.array(out), limited


def is_stale(input_age_s: float, max_age_s: float) -> bool:
    """Whether an input that is ``input_age_s`` seconds old must not move the arm.

    A negative or non-finite age (a clock that went backwards, or no input at
    all, passed as ``inf``) is stale too.
    """
    return not (0.0 <= input_age_s <= max_age_s)
