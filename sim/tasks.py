"""The study's grasping tasks: objects, where they stand, and the pre-grasp goal poses.

Pure data (no MuJoCo). All positions are in the robot's base frame, which is also
the world frame of the twin: x forward (away from the participant), y left, z up,
the table top at z = 0 under the arm base. Lengths in metres, masses in kilograms.

A task's *goal* is a pre-grasp TCP position: the TCP just in front (-x side) of the
object, at grasp height, from which the grasp action (move ``APPROACH_DISTANCE_M``
forward along +x, close the gripper, lift ``LIFT_HEIGHT_M``) encloses the object
between the fingers. The TCP orientation is the same for every task and is held
through a trial: approach axis = base +x, fingers closing along base y, see
``START_TCP_QUATERNION``. Training tasks have one goal (``"default"``); the two
experimental tasks have ``"near"`` (closer to the robot base) and ``"far"``.
Each goal also fixes where the object stands (the object moves with the goal).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Literal

import numpy as np
import numpy.typing as npt

from sim.errors import UnknownTaskError

FloatArray = npt.NDArray[np.float64]

#: How far the grasp action moves the TCP forward (+x) before closing (m); the
#: paper's "about two inches".
APPROACH_DISTANCE_M = 0.05
#: How far the grasp action lifts the TCP (+z) after closing (m).
LIFT_HEIGHT_M = 0.05

#: Grasp depth (m) of every object: its centre this far ahead of the TCP when the
#: approach ends. The finger pads span about -0.008 .. +0.029 m ahead of the TCP;
#: contact on their outer (fingertip) half gives a parallel pinch - deeper, on the
#: inner half, the 2F-85's linkage curls the fingertips around the object.
GRASP_DEPTH_M = 0.02

ObjectShape = Literal["cylinder", "sphere", "holder"]


@dataclass(frozen=True)
class GraspObject:
    """One graspable object (a free body standing on the table).

    ``size_m`` depends on ``shape``: cylinder ``(radius, height)``, sphere
    ``(radius,)``, holder ``(depth_x, width_y, height)`` of its upright slotted block.
    ``grasp_height_m`` is the TCP height (base z) during the grasp;
    ``grasp_depth_m`` is how far the object's centre lies ahead (+x) of the TCP once
    the approach has ended (the finger pads span about -0.008 .. +0.029 m ahead of
    the TCP, centre +0.011 m). ``standoff_m`` is the height of the object's bottom
    above the table (the golf ball rests on a tee).
    """

    name: str
    description: str
    shape: ObjectShape
    size_m: tuple[float, ...]
    mass_kg: float
    grasp_height_m: float
    grasp_depth_m: float
    standoff_m: float = 0.0

    @property
    def centre_height_m(self) -> float:
        """Height (base z, m) of the object's geometric centre when it stands at rest."""
        if self.shape == "sphere":
            return self.standoff_m + self.size_m[0]
        return self.standoff_m + self.size_m[-1] / 2.0


@dataclass(frozen=True)
class Task:
    """A grasping task: its object and, per goal name, where the object stands.

    ``placements`` maps goal name -> object centre (x, y) on the table (base frame, m).
    ``tee`` says whether a golf tee (fixed to the table) holds the object.
    """

    name: str
    object: GraspObject
    placements: Mapping[str, tuple[float, float]]
    experimental: bool
    tee: bool = False
    goals: tuple[str, ...] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "goals", tuple(self.placements))
        object.__setattr__(self, "placements", MappingProxyType(dict(self.placements)))


#: Golf tee (fixed to the table under the ball): stem radius, top-ring radius (m).
TEE_STEM_RADIUS_M = 0.0025
TEE_CUP_RADIUS_M = 0.0065
#: Height of the tee's top (where its three prongs end) above the table (m).
TEE_HEIGHT_M = 0.052

_GOLF_BALL_RADIUS_M = 0.04267 / 2.0
# The ball rests on three prongs at radius TEE_CUP_RADIUS_M whose tops sit at TEE_HEIGHT_M
# (prong spheres of radius 0.0015): the ball's centre is then this high above the table.
_TEE_PRONG_RADIUS_M = 0.0015
_BALL_ON_TEE_CENTRE_M = TEE_HEIGHT_M + float(
    np.sqrt((_GOLF_BALL_RADIUS_M + _TEE_PRONG_RADIUS_M) ** 2 - TEE_CUP_RADIUS_M**2)
    - _TEE_PRONG_RADIUS_M
)

PRINGLES = GraspObject(
    name="pringles",
    description="Pringles can (cardboard tube, 7.5 cm diameter, 23 cm tall)",
    shape="cylinder",
    size_m=(0.0375, 0.23),
    mass_kg=0.20,
    grasp_height_m=0.10,
    grasp_depth_m=GRASP_DEPTH_M,
)
HOLDER = GraspObject(
    name="holder",
    description=(
        "object holder built for the robot: a 3D-printed base plate (10 x 10 x 1.5 cm) with an "
        "upright block 5 cm deep x 6 cm wide x 10 cm tall, slotted across its top half; "
        "grasped across its 6 cm width"
    ),
    shape="holder",
    size_m=(0.05, 0.06, 0.10),
    mass_kg=0.15,
    grasp_height_m=0.075,
    grasp_depth_m=GRASP_DEPTH_M,
)
TOMATO_PASTE = GraspObject(
    name="tomato_paste",
    description="small can of tomato paste (6 oz: 5.5 cm diameter, 8 cm tall)",
    shape="cylinder",
    size_m=(0.0275, 0.08),
    mass_kg=0.17,
    grasp_height_m=0.055,
    grasp_depth_m=GRASP_DEPTH_M,
)
CYLINDER = GraspObject(
    name="cylinder",
    description=(
        "tall thin cylinder: a slim 330 ml water bottle, full (5.5 cm diameter, 22 cm tall)"
    ),
    shape="cylinder",
    size_m=(0.0275, 0.22),
    mass_kg=0.35,
    grasp_height_m=0.10,
    grasp_depth_m=GRASP_DEPTH_M,
)
GOLF_BALL = GraspObject(
    name="golf_ball",
    description="golf ball (42.67 mm, 45.9 g) resting on a tee fixed to the table",
    shape="sphere",
    size_m=(_GOLF_BALL_RADIUS_M,),
    mass_kg=0.0459,
    grasp_height_m=_BALL_ON_TEE_CENTRE_M,
    grasp_depth_m=GRASP_DEPTH_M,
    standoff_m=_BALL_ON_TEE_CENTRE_M - _GOLF_BALL_RADIUS_M,
)

TASKS: Mapping[str, Task] = MappingProxyType(
    {
        t.name: t
        for t in (
            Task("pringles", PRINGLES, {"default": (0.74, -0.04)}, experimental=False),
            Task("holder", HOLDER, {"default": (0.74, 0.06)}, experimental=False),
            Task("tomato_paste", TOMATO_PASTE, {"default": (0.74, 0.0)}, experimental=False),
            Task(
                "cylinder",
                CYLINDER,
                {"near": (0.74, -0.12), "far": (0.86, 0.10)},
                experimental=True,
            ),
            Task(
                "golf_ball",
                GOLF_BALL,
                {"near": (0.74, 0.12), "far": (0.86, -0.10)},
                experimental=True,
                tee=True,
            ),
        )
    }
)

TASK_NAMES: tuple[str, ...] = tuple(TASKS)
EXPERIMENTAL_TASKS: tuple[str, ...] = ("cylinder", "golf_ball")
TRAINING_TASKS: tuple[str, ...] = ("pringles", "holder", "tomato_paste")


def get_task(task: str) -> Task:
    """The :class:`Task` called ``task``; :class:`UnknownTaskError` lists the known ones."""
    try:
        return TASKS[task]
    except KeyError:
        raise UnknownTaskError(
            f"unknown task {task!r}; known tasks: {', '.join(TASK_NAMES)}"
        ) from None


def goal_names(task: str) -> tuple[str, ...]:
    """The goal names of ``task``: ``("near", "far")`` or ``("default",)``."""
    return get_task(task).goals


def object_xy(task: str, goal: str) -> tuple[float, float]:
    """Where the task's object stands for ``goal``: centre (x, y) on the table, base frame, m."""
    t = get_task(task)
    try:
        return t.placements[goal]
    except KeyError:
        raise UnknownTaskError(
            f"task {task!r} has no goal {goal!r}; its goals: {', '.join(t.goals)}"
        ) from None


def grasp_position(task: str, goal: str) -> FloatArray:
    """TCP position at the end of the approach (base frame, m, shape (3,)): goal + approach."""
    x, y = object_xy(task, goal)
    obj = get_task(task).object
    return np.array([x - obj.grasp_depth_m, y, obj.grasp_height_m])


def goal_position(task: str, goal: str) -> FloatArray:
    """Pre-grasp TCP position of ``task``'s ``goal`` (base frame, m, shape (3,)).

    Moving ``APPROACH_DISTANCE_M`` forward (+x) from here encloses the object between
    the fingers. Raises :class:`UnknownTaskError` for an unknown task or goal.
    """
    p = grasp_position(task, goal)
    p[0] -= APPROACH_DISTANCE_M
    return p


#: Arm joint configuration of the trial start pose (rad, shape (7,)), found once by
#: IK (``sim.cartesian.solve_ik``) and hard-coded; the same for every task.
START_JOINT_POSITIONS: FloatArray = np.array(
    [
        -0.0006057435,
        0.4473699534,
        3.1474274953,
        -2.1211060886,
        0.0055400656,
        0.9976918173,
        1.5652680987,
    ]
)
#: Where the TCP sits at the start pose (base frame, m, shape (3,)): above and a little
#: behind the objects, near the Gen3's "home" pose (whose TCP is at 0.577, 0.001, 0.434),
#: with room for 10 cm of motion in every direction.
START_TCP_POSITION: FloatArray = np.array([0.64, 0.0, 0.40])
#: TCP orientation held through every trial (w, x, y, z; base frame): the TCP frame
#: is aligned with the base frame - x = approach (forward), y = finger closing axis
#: (left), z = up (the wrist camera's side).
START_TCP_QUATERNION: FloatArray = np.array([1.0, 0.0, 0.0, 0.0])

#: Safety box for the TCP (base frame, m, shape (3,)): contains the start pose, all
#: goals and grasp motions, and keeps the gripper body (which reaches 37.5 mm below the
#: TCP) above the table. Each corner is reached from the start pose along a straight
#: line without any joint-speed cap or limit ramp binding (tested). Outside it, nearer
#: the base and low (x < ~0.58 m at z < 0.1 m), joint 6 runs into its limit.
WORKSPACE_MIN: FloatArray = np.array([0.60, -0.22, 0.045])
WORKSPACE_MAX: FloatArray = np.array([0.88, 0.22, 0.50])

for _a in (
    START_JOINT_POSITIONS,
    START_TCP_POSITION,
    START_TCP_QUATERNION,
    WORKSPACE_MIN,
    WORKSPACE_MAX,
):
    _a.flags.writeable = False  # shared constants: read-only
