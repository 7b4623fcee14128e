"""The twin's bodies and visual geoms as viser nodes, and the poses sent for them."""

from __future__ import annotations

import time
from collections.abc import Iterator

import mujoco
import numpy as np
import pytest
import viser

from backend.view.probe import ViserProbe
from backend.view.scene import MujocoScene, capsule_mesh, local_poses
from sim import scene as sim_scene
from sim.twin import Twin

from ._helpers import HOST, browser_nodes, browser_state, close, pose_of

GRIPPER_BODIES = (
    "gripper/base",
    "gripper/left_driver",
    "gripper/left_pad",
    "gripper/right_follower",
    "gripper/right_silicone_pad",
)


@pytest.fixture
def server() -> Iterator[viser.ViserServer]:
    s = viser.ViserServer(host=HOST, port=0, verbose=False)
    yield s
    s.stop()


def test_every_arm_link_gripper_part_and_the_object_has_a_frame_with_its_geoms(
    server: viser.ViserServer, twin: Twin
) -> None:
    scene = MujocoScene(server, twin.model)
    nodes = browser_nodes(server.get_port(), with_arrays=True)
    for body in (*sim_scene.ARM_BODIES, *GRIPPER_BODIES, sim_scene.OBJECT_BODY):
        name = scene.body_node(body)
        assert nodes[name]["type"] == "FrameMessage", body
        assert any(n.startswith(name + "/") for n in scene.geom_nodes), f"{body} has no geom"
    # The tree follows MuJoCo's: the gripper hangs under the bracelet, the object under root.
    assert scene.body_node("gripper/base").startswith(scene.body_node("bracelet_link") + "/")
    assert scene.body_node(sim_scene.OBJECT_BODY) == "/twin/object"
    assert nodes["/twin/world/table"]["type"] == "BoxMessage"
    assert nodes["/twin/world/floor"]["type"] == "GridMessage"
    assert nodes["/twin/object/object_geom"]["type"] == "CylinderMessage"


def test_each_visual_geom_is_drawn_once_and_no_collision_geom_is(
    server: viser.ViserServer, twin: Twin
) -> None:
    m = twin.model
    scene = MujocoScene(server, m)
    visual = [g for g in range(m.ngeom) if m.geom_group[g] in (0, 1, 2)]
    assert len(scene.geom_nodes) == len(visual)
    nodes = browser_nodes(server.get_port(), with_arrays=True)
    meshes = [n for n in nodes.values() if n["type"] == "MeshMessage"]
    # One mesh per visual mesh geom (group 2), carrying exactly that mesh's vertices.
    visual_meshes = [g for g in visual if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH]
    assert len(meshes) == len(visual_meshes) > 15
    sent = sorted(n["props"]["vertices"].size // 3 for n in meshes)
    expected = sorted(int(m.mesh_vertnum[m.geom_dataid[g]]) for g in visual_meshes)
    assert sent == expected
    # Neither the finger pads' collision boxes (group 3) nor any other collision geom.
    assert not [n for n in scene.geom_nodes if "pad1" in n or "pad2" in n]


def test_a_new_browser_gets_the_poses_of_the_bodies(server: viser.ViserServer, twin: Twin) -> None:
    scene = MujocoScene(server, twin.model)
    assert scene.update(twin.data) > 0
    messages = browser_state(server.get_port())
    # Re-compose the bracelet's world pose from the relative poses sent along its path.
    path = []
    b = twin.model.body("bracelet_link").id
    while b:
        path.append(b)
        b = int(twin.model.body_parentid[b])
    pos, quat = np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])
    for body in reversed(path):
        p, q = pose_of(messages, scene.body_nodes[body])
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, quat)
        pos = pos + rot.reshape(3, 3) @ p
        out = np.zeros(4)
        mujoco.mju_mulQuat(out, quat, q)
        quat = out
    bracelet = twin.model.body("bracelet_link").id
    assert close(pos, twin.data.xpos[bracelet])
    assert close(quat, twin.data.xquat[bracelet])


def test_local_poses_recompose_to_the_world_poses(twin: Twin) -> None:
    for _ in range(50):
        twin.step(np.array([0.05, -0.04, 0.03]), 0.002)
    m, d = twin.model, twin.data
    child = np.arange(1, m.nbody)
    parent = np.asarray(m.body_parentid)[child]
    lp, lq = np.zeros((child.size, 3)), np.zeros((child.size, 4))
    local_poses(d.xpos, d.xquat, child, parent, lp, lq)
    for row, b in enumerate(child):
        p = int(m.body_parentid[b])
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, d.xquat[p])
        q = np.zeros(4)
        mujoco.mju_mulQuat(q, d.xquat[p], lq[row])
        assert close(d.xpos[p] + rot.reshape(3, 3) @ lp[row], d.xpos[b], 1e-12)
        assert close(q, d.xquat[b], 1e-12)


def test_only_moved_bodies_are_sent_and_a_still_arm_sends_nothing(
    server: viser.ViserServer, twin: Twin
) -> None:
    m = twin.model
    for _ in range(200):  # let the object settle on the table first (0.4 s)
        twin.step(np.zeros(3), 0.002)
    scene = MujocoScene(server, m)
    jointed = [b for b in range(m.nbody) if m.body_jntnum[b] > 0 or m.body_mocapid[b] >= 0]
    assert scene.update(twin.data) == len(jointed) == 16  # 7 arm links, 8 finger links, object
    assert scene.update(twin.data) == 0
    for _ in range(50):
        twin.step(np.array([0.05, 0.04, 0.03]), 0.002)
    changed = scene.changed_bodies(twin.data.xpos, twin.data.xquat)
    moved = {scene.body_nodes[b].rsplit("/", 1)[1] for b in changed}
    assert len(moved & set(sim_scene.ARM_BODIES)) >= 5
    assert "gripper.base" not in moved  # fixed on the bracelet: its relative pose never changes
    assert "object" not in moved  # resting on the table (its jitter is below the tolerance)


def test_non_finite_poses_are_never_sent(server: viser.ViserServer, twin: Twin) -> None:
    scene = MujocoScene(server, twin.model)
    xpos, xquat = twin.data.xpos.copy(), twin.data.xquat.copy()
    obj = twin.model.body(sim_scene.OBJECT_BODY).id
    xpos[obj] = np.nan
    assert obj not in scene.changed_bodies(xpos, xquat)
    with pytest.raises(ValueError, match="rebuild"):
        scene.changed_bodies(xpos[:-1], xquat[:-1])


def test_rebuild_for_another_task_keeps_the_robot_and_swaps_object_and_tee(
    server: viser.ViserServer, twin: Twin
) -> None:
    scene = MujocoScene(server, twin.model)
    scene.update(twin.data)
    robot_nodes = [n for n in scene.node_names() if "/shoulder_link" in n]
    handles_before = {n: server.scene._handle_from_node_name[n] for n in robot_nodes}
    twin.reset("golf_ball", "near")
    assert twin.model is not scene.model
    scene.rebuild(twin.model)
    assert scene.model is twin.model
    assert scene.update(twin.data) > 0
    # The robot's nodes were kept (not sent again); the object is now a sphere; the tee exists.
    for name, handle in handles_before.items():
        assert server.scene._handle_from_node_name[name] is handle
    nodes = browser_nodes(server.get_port(), with_arrays=True)
    assert nodes["/twin/object/object_geom"]["type"] == "IcosphereMessage"
    assert scene.body_node(sim_scene.TEE_BODY) in nodes
    assert "/twin/tee/tee_stem" in nodes
    # And back: the tee goes.
    twin.reset("cylinder", "far")
    scene.rebuild(twin.model)
    nodes = browser_nodes(server.get_port(), with_arrays=True)
    assert "/twin/tee" not in nodes
    assert nodes["/twin/object/object_geom"]["type"] == "CylinderMessage"


PRIMITIVES_XML = """
<mujoco>
  <worldbody>
    <geom name="ground" type="plane" size="1 1 0.1" rgba="0.2 0.3 0.4 1"/>
    <body name="thing" pos="0 0 0.5">
      <freejoint/>
      <geom name="capsule" type="capsule" size="0.02 0.05" rgba="1 0 0 1"/>
      <geom name="ellipsoid" type="ellipsoid" size="0.03 0.02 0.01" pos="0.1 0 0"/>
      <geom name="box" type="box" size="0.01 0.02 0.03" pos="0.2 0 0" rgba="0 1 0 0.5"/>
      <geom name="hidden" type="sphere" size="0.01" group="3"/>
      <geom name="clear" type="sphere" size="0.01" rgba="1 1 1 0"/>
    </body>
  </worldbody>
</mujoco>
"""


def test_primitives_capsule_ellipsoid_box_plane(server: viser.ViserServer) -> None:
    model = mujoco.MjModel.from_xml_string(PRIMITIVES_XML)
    scene = MujocoScene(server, model, root="/prims")
    nodes = browser_nodes(server.get_port(), with_arrays=True)
    assert nodes["/prims/thing/capsule"]["type"] == "MeshMessage"
    ellipsoid = nodes["/prims/thing/ellipsoid"]
    assert ellipsoid["type"] == "IcosphereMessage"
    assert close(ellipsoid["props"]["scale"], (0.03, 0.02, 0.01))
    box = nodes["/prims/thing/box"]
    assert close(box["props"]["dimensions"], (0.02, 0.04, 0.06))
    assert box["props"]["opacity"] == pytest.approx(0.5)
    assert nodes["/prims/world/ground"]["type"] == "GridMessage"
    assert "/prims/thing/hidden" not in nodes  # group 3
    assert "/prims/thing/clear" not in nodes  # fully transparent
    assert set(scene.geom_nodes) == {
        "/prims/world/ground",
        "/prims/thing/capsule",
        "/prims/thing/ellipsoid",
        "/prims/thing/box",
    }


def test_capsule_mesh_is_a_closed_capsule_along_z() -> None:
    vertices, faces = capsule_mesh(0.02, 0.05)
    assert faces.max() < len(vertices)
    assert vertices[:, 2].max() == pytest.approx(0.07)
    assert vertices[:, 2].min() == pytest.approx(-0.07)
    radial = np.hypot(vertices[:, 0], vertices[:, 1])
    assert radial.max() == pytest.approx(0.02, rel=1e-6)
    # Closed: every edge is shared by two faces, but for the zero-length ones at the poles.
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    assert counts.max() == 2
    lengths = np.linalg.norm(vertices[unique[:, 0]] - vertices[unique[:, 1]], axis=1)
    assert np.all(lengths[counts == 1] < 1e-9)


def test_the_fast_pose_path_sends_what_the_public_setters_send(twin: Twin) -> None:
    for _ in range(30):
        twin.step(np.array([0.04, 0.03, -0.02]), 0.002)
    received = []
    for fast in (True, False):
        s = viser.ViserServer(host=HOST, port=0, verbose=False)
        try:
            scene = MujocoScene(s, twin.model, fast_poses=fast)
            assert scene.fast_poses is fast
            scene.update(twin.data)
            messages = browser_state(s.get_port())
        finally:
            s.stop()
        poses = {
            (m["type"], m["name"]): m.get("position", m.get("wxyz"))
            for m in messages
            if m["type"] in ("SetPositionMessage", "SetOrientationMessage")
        }
        received.append(poses)
    fast_poses, public_poses = received
    assert fast_poses.keys() == public_poses.keys()
    for key, value in fast_poses.items():
        assert close(value, public_poses[key], 1e-12), key


def test_a_client_scene_reaches_only_its_own_browser(server: viser.ViserServer, twin: Twin) -> None:
    with ViserProbe(HOST, server.get_port()) as mine, ViserProbe(HOST, server.get_port()) as other:
        mine.initial_state()
        other.initial_state()
        mine.send_camera()
        deadline = time.monotonic() + 5.0
        while not server.get_clients() and time.monotonic() < deadline:
            time.sleep(0.02)
        (client,) = server.get_clients().values()
        scene = MujocoScene(client, twin.model, root="/mine")
        scene.update(twin.data)
        got_mine = {m.get("name") for m in mine.read_for(0.5)}
        got_other = {m.get("name") for m in other.read_for(0.2)}
    assert scene.body_node("bracelet_link") in got_mine
    assert not [n for n in got_other if n and n.startswith("/mine")]
