"""What the 3D view draws of a robot's scene: the task, and every body's pose in it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True, eq=False)
class ScenePoses:
    """The scene at one instant, as the 3D view draws it; every pose in the base frame.

    ``task`` names the scene (``sim.scene.build_model(task)`` is the model the
    bodies belong to, in its body order); ``xpos_base_m`` (nbody, 3) in m and
    ``xquat_base`` (nbody, 4) as (w, x, y, z) are the bodies' poses: the arm at
    its joint positions, the gripper, the task's object. ``p_tcp_base_m`` (3,) is
    the TCP's position in m. The arrays are copies, owned by the reader.
    """

    task: str
    xpos_base_m: FloatArray
    xquat_base: FloatArray
    p_tcp_base_m: FloatArray
