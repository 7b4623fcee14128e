"""Building the twin's MuJoCo scene with ``mujoco.MjSpec``.

The scene: a table whose top is the plane z = 0 of the world frame, the Kinova Gen3
standing on it with its base frame equal to the world frame (x forward, away from
the participant; y left; z up), a Robotiq 2F-85 mounted on the arm as Menagerie's
Gen3 notes say, a TCP site ``tcp``, and one task's object as a free body on the table
(plus, for the golf ball, a tee fixed to the table).

Element names in the compiled model: arm joints/actuators ``joint_1`` .. ``joint_7``
(position actuators; ctrl = joint targets in rad, plus a velocity lead, see
``sim.cartesian``), gripper elements prefixed
``gripper/`` (actuator ``gripper/fingers_actuator``, ctrl 0 = open .. 255 = closed),
TCP site ``tcp``, object body ``object`` with free joint ``object_free``, tee body
``tee`` (a mocap body, so the twin can move it per goal), table geom ``table``.
"""

from __future__ import annotations

import logging
import os
import threading

import mujoco
import numpy as np

from sim import tasks
from sim.menagerie import load_arm_spec, load_gripper_spec

_log = logging.getLogger(__name__)

#: Gripper base pose on ``bracelet_link`` (Menagerie's Gen3 notes; ``base_mount`` omitted).
GRIPPER_BASE_POS = (0.0, 0.0, -0.06149039)
GRIPPER_BASE_QUAT = (0.0, -1.0, 1.0, 0.0)
#: TCP on ``bracelet_link`` (m): the Kortex tool frame, 0.12 m beyond the gripper base.
TCP_POS_IN_BRACELET = (0.0, 0.0, -0.181525)
#: TCP site orientation on ``bracelet_link``, as the site axes in bracelet coordinates:
#: x = approach (bracelet -z, out through the fingers), y = finger closing axis
#: (bracelet +x = gripper base -y), z = x cross y (bracelet -y, the wrist camera's side).
TCP_AXES_IN_BRACELET = np.array(
    [[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]]
)  # columns are the site's x, y, z axes

ARM_JOINTS = tuple(f"joint_{i}" for i in range(1, 8))
ARM_BODIES = (
    "base_link",
    "shoulder_link",
    "half_arm_1_link",
    "half_arm_2_link",
    "forearm_link",
    "spherical_wrist_1_link",
    "spherical_wrist_2_link",
    "bracelet_link",
)
GRIPPER_PREFIX = "gripper/"
GRIPPER_ACTUATOR = GRIPPER_PREFIX + "fingers_actuator"
#: Finger pad collision boxes (two per pad), named after the Menagerie model.
LEFT_PAD_GEOMS = (GRIPPER_PREFIX + "left_pad1", GRIPPER_PREFIX + "left_pad2")
RIGHT_PAD_GEOMS = (GRIPPER_PREFIX + "right_pad1", GRIPPER_PREFIX + "right_pad2")
TCP_SITE = "tcp"
OBJECT_BODY = "object"
OBJECT_JOINT = "object_free"
TEE_BODY = "tee"
TABLE_GEOM = "table"

#: Table top (world z = 0) extent: x from -0.25 to 1.05 m, y from -0.6 to 0.6 m.
TABLE_HALF_SIZE = (0.65, 0.60, 0.02)
TABLE_CENTRE = (0.40, 0.0, -0.02)
TABLE_LEG_HEIGHT = 0.72

# Contact parameters for the objects (the pads have priority 1 in the Menagerie model,
# so pad-object contacts use the pads' friction 0.7/0.6 and solref 0.004).
_OBJECT_FRICTION = (0.8, 0.01, 0.0001)  # sliding, torsional, rolling
_OBJECT_SOLREF = (0.01, 1.0)  # time constant (s), damping ratio
_OBJECT_SOLIMP = (0.95, 0.99, 0.001, 0.5, 2.0)
_TABLE_FRICTION = (0.6, 0.005, 0.0001)

_OBJECT_RGBA = {
    "pringles": (0.80, 0.10, 0.10, 1.0),
    "holder": (0.15, 0.45, 0.85, 1.0),
    "tomato_paste": (0.85, 0.25, 0.10, 1.0),
    "cylinder": (0.55, 0.80, 0.95, 0.9),
    "golf_ball": (0.97, 0.97, 0.95, 1.0),
}


def _tcp_quat_in_bracelet() -> list[float]:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, TCP_AXES_IN_BRACELET.flatten())
    return [float(v) for v in quat]


def robot_spec(*, timestep: float = 0.002) -> mujoco.MjSpec:
    """The Gen3 with its 2F-85, TCP site and options set, as a fresh MjSpec (no table).

    ``timestep`` in seconds. Follows Menagerie's notes: elliptic cone and impratio set
    before attaching, arm keyframes deleted before attaching, ``base_mount`` omitted,
    base/shoulder contact excluded, gravity compensation on the robot's bodies.
    """
    arm = load_arm_spec()
    gripper = load_gripper_spec()

    arm.modelname = "soalab_twin"
    arm.option.timestep = timestep
    arm.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    arm.option.impratio = gripper.option.impratio  # 10, as the 2F-85 model asks
    arm.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    for key in list(arm.keys):
        arm.delete(key)

    bracelet = arm.body("bracelet_link")
    frame = bracelet.add_frame()
    base = frame.attach_body(gripper.body("base"), GRIPPER_PREFIX, "")
    base.pos = list(GRIPPER_BASE_POS)
    base.quat = list(GRIPPER_BASE_QUAT)

    bracelet.add_site(
        name=TCP_SITE,
        pos=list(TCP_POS_IN_BRACELET),
        quat=_tcp_quat_in_bracelet(),
        size=[0.006, 0.0, 0.0],
        rgba=[1.0, 0.5, 0.0, 0.6],
        group=4,
    )
    arm.add_exclude(bodyname1="base_link", bodyname2="shoulder_link")
    for body in arm.bodies:
        if body.name != "world":
            body.gravcomp = 1.0  # the real arm compensates gravity (and its gripper's)
    return arm


def _add_environment(spec: mujoco.MjSpec) -> None:
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 960
    spec.stat.center = [0.4, 0.0, 0.2]
    spec.stat.extent = 1.0
    spec.add_texture(
        name="grid",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.20, 0.22, 0.25],
        rgb2=[0.25, 0.27, 0.30],
        width=300,
        height=300,
    )
    grid = spec.add_material(name="floor", texrepeat=[8.0, 8.0])
    grid.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "grid"
    spec.add_material(name="table", rgba=[0.62, 0.50, 0.38, 1.0])

    world = spec.worldbody
    world.add_light(
        name="top",
        pos=[0.4, 0.0, 2.0],
        dir=[0.0, 0.0, -1.0],
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
    )
    world.add_light(name="front", pos=[1.5, -1.0, 1.5], dir=[-1.0, 0.7, -1.0], castshadow=False)
    world.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[3.0, 3.0, 0.05],
        pos=[0.0, 0.0, -TABLE_LEG_HEIGHT - 2 * TABLE_HALF_SIZE[2]],
        material="floor",
    )
    world.add_geom(
        name=TABLE_GEOM,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=list(TABLE_HALF_SIZE),
        pos=list(TABLE_CENTRE),
        material="table",
        friction=list(_TABLE_FRICTION),
    )
    hx, hy, hz = TABLE_HALF_SIZE
    cx, cy, _ = TABLE_CENTRE
    for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        world.add_geom(
            name=f"table_leg_{i}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.025, 0.025, TABLE_LEG_HEIGHT / 2],
            pos=[cx + sx * (hx - 0.05), cy + sy * (hy - 0.05), -2 * hz - TABLE_LEG_HEIGHT / 2],
            material="table",
            contype=0,
            conaffinity=0,
        )


def _object_geom_defaults(geom: mujoco.MjsGeom, rgba: tuple[float, ...]) -> None:
    geom.friction = list(_OBJECT_FRICTION)
    geom.solref = list(_OBJECT_SOLREF)
    geom.solimp = list(_OBJECT_SOLIMP)
    geom.condim = 4
    geom.rgba = list(rgba)


def _add_object(spec: mujoco.MjSpec, task: tasks.Task) -> None:
    """The task's object as free body ``object`` (placed by the twin at reset)."""
    obj = task.object
    body = spec.worldbody.add_body(name=OBJECT_BODY, pos=[0.5, 0.0, obj.centre_height_m])
    body.add_freejoint(name=OBJECT_JOINT)
    rgba = _OBJECT_RGBA[obj.name]
    if obj.shape == "cylinder":
        radius, height = obj.size_m
        geom = body.add_geom(
            name="object_geom",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[radius, height / 2, 0.0],
            mass=obj.mass_kg,
        )
        _object_geom_defaults(geom, rgba)
    elif obj.shape == "sphere":
        (radius,) = obj.size_m
        geom = body.add_geom(
            name="object_geom",
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[radius, 0.0, 0.0],
            mass=obj.mass_kg,
        )
        _object_geom_defaults(geom, rgba)
    else:
        _add_holder_geoms(body, obj, rgba)


def _add_holder_geoms(
    body: mujoco.MjsBody, obj: tasks.GraspObject, rgba: tuple[float, ...]
) -> None:
    """Holder: base plate plus an upright block with a 12 mm slot across its top half.

    Body frame at the block's geometric centre (the whole holder's centre height).
    """
    depth, width, height = obj.size_m
    plate = (0.10, 0.10, 0.015)
    slot = 0.012
    solid = height / 2  # lower half of the block is solid
    # (name, half sizes, centre z relative to the bottom, centre x)
    wall_depth = (depth - slot) / 2
    parts = [
        ("holder_plate", (plate[0] / 2, plate[1] / 2, plate[2] / 2), plate[2] / 2, 0.0),
        ("holder_block", (depth / 2, width / 2, solid / 2), solid / 2, 0.0),
        (
            "holder_wall_back",
            (wall_depth / 2, width / 2, (height - solid) / 2),
            solid + (height - solid) / 2,
            -(slot + wall_depth) / 2,
        ),
        (
            "holder_wall_front",
            (wall_depth / 2, width / 2, (height - solid) / 2),
            solid + (height - solid) / 2,
            (slot + wall_depth) / 2,
        ),
    ]
    volume = sum(8 * h[0] * h[1] * h[2] for _, h, _, _ in parts)
    density = obj.mass_kg / volume
    for name, half, z_bottom, x in parts:
        geom = body.add_geom(
            name=name,
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=list(half),
            pos=[x, 0.0, z_bottom - height / 2],
            density=density,
        )
        _object_geom_defaults(geom, rgba)


def _add_tee(spec: mujoco.MjSpec) -> None:
    """Golf tee, fixed to the table: a mocap body (static; the twin moves it per goal)."""
    tee = spec.worldbody.add_body(name=TEE_BODY, mocap=True, pos=[0.5, 0.0, 0.0])
    stem_h = tasks.TEE_HEIGHT_M - 0.004
    wood = [0.90, 0.75, 0.45, 1.0]
    tee.add_geom(
        name="tee_stem",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[tasks.TEE_STEM_RADIUS_M, stem_h / 2, 0.0],
        pos=[0.0, 0.0, stem_h / 2],
        rgba=wood,
    )
    tee.add_geom(
        name="tee_cup",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[tasks.TEE_CUP_RADIUS_M, 0.002, 0.0],
        pos=[0.0, 0.0, stem_h + 0.002],
        rgba=wood,
        contype=0,
        conaffinity=0,
    )
    prong_r = 0.0015
    for i in range(3):
        a = 2 * np.pi * i / 3
        geom = tee.add_geom(
            name=f"tee_prong_{i}",
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[prong_r, 0.0, 0.0],
            pos=[
                tasks.TEE_CUP_RADIUS_M * np.cos(a),
                tasks.TEE_CUP_RADIUS_M * np.sin(a),
                tasks.TEE_HEIGHT_M - prong_r,
            ],
            rgba=wood,
        )
        geom.friction = [0.8, 0.01, 0.001]


def scene_spec(task: str, *, timestep: float = 0.002) -> mujoco.MjSpec:
    """The full scene for ``task`` (robot, table, object, tee) as a fresh MjSpec."""
    t = tasks.get_task(task)
    spec = robot_spec(timestep=timestep)
    _add_environment(spec)
    _add_object(spec, t)
    if t.tee:
        _add_tee(spec)
    return spec


_cache: dict[tuple[str, float, str | None], mujoco.MjModel] = {}
_cache_lock = threading.Lock()


def build_model(task: str, *, timestep: float = 0.002) -> mujoco.MjModel:
    """The compiled scene for ``task`` (``timestep`` in s); treat the model as read-only.

    Cached per task, timestep and value of ``MENAGERIE_ROOT`` (so pointing
    ``MENAGERIE_ROOT`` elsewhere rebuilds). The first build of a task takes about
    0.1-0.5 s. Raises :class:`sim.errors.UnknownTaskError` for an unknown task and
    :class:`sim.errors.ModelUnavailableError` when the Menagerie models cannot be found.
    """
    tasks.get_task(task)  # validates the name
    key = (task, float(timestep), os.environ.get("MENAGERIE_ROOT"))
    with _cache_lock:
        model = _cache.get(key)
        if model is None:
            model = scene_spec(task, timestep=timestep).compile()
            _cache[key] = model
            _log.info(
                "compiled the twin scene for %r: nq=%d nv=%d nu=%d ngeom=%d",
                task,
                model.nq,
                model.nv,
                model.nu,
                model.ngeom,
            )
    return model


def clear_cache() -> None:
    """Forget every compiled model."""
    with _cache_lock:
        _cache.clear()
