"""The twin's visual geometry as viser scene nodes, and their per-frame poses.

Layout: the MuJoCo kinematic tree as a viser node tree under ``root`` (default
``/twin``). The world body is ``/twin/world`` (table, floor); every other body
is a frame node under its parent body's, or directly under ``root`` when its
parent is the world: ``/twin/base_link/shoulder_link/.../bracelet_link/
gripper.base/...``, ``/twin/object``. A ``/`` in a MuJoCo name becomes ``.``;
unnamed bodies are ``body<id>``. :meth:`MujocoScene.body_node` gives a body's
path. Under each body frame hang its visual geoms at their fixed offsets
(``geom_pos``/``geom_quat``), named after the geom, or ``geom<id>``.

Which geoms: those of the groups in ``groups``, by default 0, 1 and 2, the
groups MuJoCo's own viewer shows. Menagerie's Gen3 and 2F-85 put their visual
meshes in group 2 and their collision geoms in group 3; the scene's table,
floor, object and tee are group 0. So the picture shows each part once.

Poses: from the bodies' world poses (``data.xpos``, ``data.xquat``; quaternions
are (w, x, y, z) in both MuJoCo and viser) each body's pose in its parent's
frame is computed (vectorized) and only the bodies whose relative pose moved
since last sent (beyond :data:`POSITION_TOL_M` / :data:`QUAT_TOL`) are sent,
inside the owner's ``atomic()``, so a frame arrives as one batch. A moving arm
with still fingers is then 7 nodes, not 21, and a still arm costs nothing.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Collection, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Any

import mujoco
import numpy as np
import numpy.typing as npt
import viser
from viser import _messages as _viser_messages  # for the direct pose path (PoseWriter)

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
IndexArray = npt.NDArray[np.intp]
Vector = Sequence[float] | FloatArray
SceneTarget = viser.ViserServer | viser.ClientHandle

#: Geom groups drawn by default (MuJoCo's viewer default; Menagerie collision is group 3).
VISUAL_GROUPS: tuple[int, ...] = (0, 1, 2)
#: A body is re-sent when its position relative to its parent moved more than this (m)
#: since last sent (a free object resting on the table jitters by a few um) ...
POSITION_TOL_M = 5e-5
#: ... or a quaternion component changed more than this (about 2e-4 rad, 0.01 deg).
QUAT_TOL = 1e-4
#: MuJoCo's default geom rgba: a geom with a material and this rgba takes the material's colour.
_DEFAULT_GEOM_RGBA = (0.5, 0.5, 0.5, 1.0)

_G = mujoco.mjtGeom


def node_name(name: str, fallback: str) -> str:
    """A viser path segment for a MuJoCo element name (``/`` becomes ``.``)."""
    return name.replace("/", ".") if name else fallback


@dataclass(frozen=True)
class _BodySpec:
    """What is drawn for one body; equal specs (and paths) let a rebuild keep its nodes."""

    fixed: bool  # no joint and not mocap: its pose in its parent's frame never changes
    pos: tuple[float, ...]  # body_pos: that pose, when fixed
    quat: tuple[float, ...]
    geoms: tuple[_GeomSpec, ...]


@dataclass(frozen=True)
class _GeomSpec:
    """What is needed to draw one geom (also its identity, to reuse nodes on rebuild)."""

    name: str  # node path segment under the body
    kind: int  # mjtGeom
    size: tuple[float, ...]
    pos: tuple[float, ...]
    quat: tuple[float, ...]
    rgba: tuple[float, ...]
    mesh: int  # mesh id (-1 for primitives); its identity is in mesh_key
    mesh_key: tuple[Any, ...]


def _rounded(values: npt.ArrayLike) -> tuple[float, ...]:
    return tuple(round(float(v), 9) for v in np.asarray(values).ravel())


def _texture_mean_rgb(model: mujoco.MjModel, tex: int) -> npt.NDArray[np.float64] | None:
    """Mean RGB (0..1) of texture ``tex`` (a stand-in for textures, which the view does not map)."""
    if tex < 0:
        return None
    nchannel = int(model.tex_nchannel[tex])
    n = int(model.tex_width[tex]) * int(model.tex_height[tex]) * nchannel
    adr = int(model.tex_adr[tex])
    texels = np.asarray(model.tex_data[adr : adr + n], dtype=np.float64)
    if nchannel < 3 or texels.size == 0:
        return None
    return texels.reshape(-1, nchannel)[:, :3].mean(axis=0) / 255.0


def geom_rgba(model: mujoco.MjModel, geom: int) -> tuple[float, float, float, float]:
    """The colour MuJoCo draws ``geom`` in: its rgba, or its material's if the rgba is the default.

    A textured material is approximated by its texture's mean colour times the material rgba.
    """
    rgba = np.array(model.geom_rgba[geom], dtype=np.float64)
    mat = int(model.geom_matid[geom])
    if mat >= 0 and np.allclose(rgba, _DEFAULT_GEOM_RGBA):
        rgba = np.array(model.mat_rgba[mat], dtype=np.float64)
        tex = int(model.mat_texid[mat, int(mujoco.mjtTextureRole.mjTEXROLE_RGB)])
        mean = _texture_mean_rgb(model, tex)
        if mean is not None:
            rgba[:3] *= mean
    r, g, b, a = (float(v) for v in np.clip(rgba, 0.0, 1.0))
    return r, g, b, a


def _geom_spec(model: mujoco.MjModel, g: int) -> _GeomSpec:
    mesh = int(model.geom_dataid[g]) if int(model.geom_type[g]) == _G.mjGEOM_MESH else -1
    mesh_key: tuple[Any, ...] = ()
    if mesh >= 0:
        mesh_key = (
            model.mesh(mesh).name,
            int(model.mesh_vertnum[mesh]),
            int(model.mesh_facenum[mesh]),
        )
    return _GeomSpec(
        name=node_name(model.geom(g).name, f"geom{g}"),
        kind=int(model.geom_type[g]),
        size=_rounded(model.geom_size[g]),
        pos=_rounded(model.geom_pos[g]),
        quat=_rounded(model.geom_quat[g]),
        rgba=_rounded(geom_rgba(model, g)),
        mesh=mesh,
        mesh_key=mesh_key,
    )


def capsule_mesh(
    radius: float, half_length: float, *, segments: int = 24, rings: int = 6
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.uint32]]:
    """A closed capsule along z (MuJoCo's convention): vertices (V, 3), faces (F, 3)."""
    # Latitude rings from the top pole to the bottom pole; the hemispheres are pushed
    # apart by +-half_length, and the equator is duplicated to form the cylinder part.
    lat = np.concatenate(
        [np.linspace(0.0, np.pi / 2, rings + 1), np.linspace(np.pi / 2, np.pi, rings + 1)]
    )
    shift = np.where(np.arange(lat.size) <= rings, half_length, -half_length)
    lon = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    sin_lat, cos_lat = np.sin(lat)[:, None], np.cos(lat)[:, None]
    x = radius * sin_lat * np.cos(lon)[None, :]
    y = radius * sin_lat * np.sin(lon)[None, :]
    z = radius * cos_lat + shift[:, None] + 0.0 * lon[None, :]
    vertices = np.stack([x, y, z], axis=-1).reshape(-1, 3).astype(np.float32)
    faces = []
    n_rows = lat.size
    for i in range(n_rows - 1):
        for j in range(segments):
            a = i * segments + j
            b = i * segments + (j + 1) % segments
            c = (i + 1) * segments + j
            d = (i + 1) * segments + (j + 1) % segments
            faces.append((a, c, b))
            faces.append((b, c, d))
    return vertices, np.asarray(faces, dtype=np.uint32)


def _floats(v: Vector) -> list[float]:
    return v.tolist() if isinstance(v, np.ndarray) else [float(c) for c in v]


class PoseWriter:
    """Sends scene-node poses: viser's public setters, or the same messages queued directly.

    The public ``handle.position = ...`` setter costs about 50 us (it validates and
    compares with ``np.allclose``), GIL held, beside the 500 Hz control loop. The
    fast path builds the very ``SetPositionMessage``/``SetOrientationMessage`` the
    setters build and queues it through the scene's own ``_queue_scene_message``
    (which stamps the owner, server or client), keeping the handle's pose arrays in
    sync, for about 5 us. It relies on viser internals (checked at construction;
    ``tests/view`` checks that a browser receives the same as via the setters); if
    they are missing, the public setters are used.
    """

    def __init__(self, scene: viser.SceneApi, *, fast: bool = True) -> None:
        self._queue: Callable[[Any], None] | None = None
        self._position_msg: Any = None
        self._orientation_msg: Any = None
        if fast:
            try:
                queue = scene._queue_scene_message
                self._position_msg = _viser_messages.SetPositionMessage
                self._orientation_msg = _viser_messages.SetOrientationMessage
                probe = self._position_msg("/", (0.0, 0.0, 0.0))
                if callable(queue) and hasattr(probe, "owner"):
                    self._queue = queue
            except (AttributeError, TypeError) as exc:
                log.warning("viser's pose messages are not as expected (%s): using setters", exc)
        self.fast = self._queue is not None

    def position(self, handle: viser.SceneNodeHandle, position: Vector) -> None:
        """Set ``handle``'s position (3,) in m (in its parent's frame)."""
        queue = self._queue
        if queue is None:
            handle.position = np.asarray(position, dtype=float)
            return
        values = _floats(position)
        handle.position[:] = values  # the public getter returns the handle's own array
        queue(self._position_msg(handle.name, tuple(values)))

    def orientation(self, handle: viser.SceneNodeHandle, wxyz: Vector) -> None:
        """Set ``handle``'s orientation, a unit quaternion (w, x, y, z)."""
        queue = self._queue
        if queue is None:
            handle.wxyz = np.asarray(wxyz, dtype=float)
            return
        values = _floats(wxyz)
        handle.wxyz[:] = values
        queue(self._orientation_msg(handle.name, tuple(values)))


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """Row-wise cross product of (n, 3) arrays (``np.cross`` costs ~5x more on small arrays)."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    out = np.empty_like(a)
    np.subtract(a1 * b2, a2 * b1, out=out[:, 0])
    np.subtract(a2 * b0, a0 * b2, out=out[:, 1])
    np.subtract(a0 * b1, a1 * b0, out=out[:, 2])
    return out


def local_poses(
    xpos: FloatArray,
    xquat: FloatArray,
    child: IndexArray,
    parent: IndexArray,
    out_pos: FloatArray,
    out_quat: FloatArray,
) -> None:
    """Bodies' poses in their parents' frames, from the world poses.

    ``xpos`` (nbody, 3), ``xquat`` (nbody, 4) (w, x, y, z) world poses; ``child`` and
    ``parent`` (k,) body ids. Writes p_local = R_parent^T (p - p_parent) into
    ``out_pos`` (k, 3) and q_local = conj(q_parent) q into ``out_quat`` (k, 4).
    """
    qp = xquat[parent]
    w = qp[:, :1]
    u = -qp[:, 1:]  # vector part of conj(q_parent)
    d = xpos[child] - xpos[parent]
    t = _cross(u, d)
    t *= 2.0
    np.add(d, w * t, out=out_pos)
    out_pos += _cross(u, t)
    q = xquat[child]
    w2 = q[:, :1]
    v2 = q[:, 1:]
    out_quat[:, :1] = w * w2 - (u * v2).sum(axis=1, keepdims=True)
    out_quat[:, 1:] = w * v2 + w2 * u + _cross(u, v2)


class _RelativePoseMemo:
    """The last relative poses computed, so that two scenes showing one frame compute
    them once (the participant's and the experimenter's).

    A hit needs the same model object and equal pose arrays (compared by value:
    callers may pass live ``MjData`` arrays); it returns the very result arrays,
    which callers only read. One slot, replaced whole, so concurrent users at worst
    compute again.
    """

    def __init__(self) -> None:
        self._slot: tuple[Any, ...] = ()

    def get(
        self,
        model: mujoco.MjModel,
        xpos: FloatArray,
        xquat: FloatArray,
        child: IndexArray,
        parent: IndexArray,
    ) -> tuple[FloatArray, FloatArray]:
        slot = self._slot
        if (
            slot
            and slot[0] is model
            and np.array_equal(slot[1], xpos)
            and np.array_equal(slot[2], xquat)
        ):
            return slot[3], slot[4]
        lp = np.empty((child.size, 3))
        lq = np.empty((child.size, 4))
        local_poses(xpos, xquat, child, parent, lp, lq)
        self._slot = (model, xpos.copy(), xquat.copy(), lp, lq)
        return lp, lq


_RELATIVE_POSES = _RelativePoseMemo()


class MujocoScene:
    """A MuJoCo model's bodies and visual geoms, drawn in one viser scene.

    ``target`` is a ``viser.ViserServer`` (every client sees the nodes) or one
    ``viser.ClientHandle`` (only that client does); both give the scene and the
    ``atomic()`` batching. ``groups`` are the geom groups drawn. ``fast_poses``
    selects the direct pose-message path (see :class:`PoseWriter`).

    Not thread-safe: build, update and rebuild from one thread (the view publisher's).
    """

    def __init__(
        self,
        target: SceneTarget,
        model: mujoco.MjModel,
        *,
        root: str = "/twin",
        groups: Collection[int] = VISUAL_GROUPS,
        fast_poses: bool = True,
    ) -> None:
        if not root.startswith("/") or root.endswith("/") or root == "/":
            raise ValueError(f"root must look like '/name', got {root!r}")
        self._target = target
        self._scene: viser.SceneApi = target.scene
        self.root = root
        self.groups = frozenset(int(g) for g in groups)
        self._writer = PoseWriter(self._scene, fast=fast_poses)
        self._root_handle = self._scene.add_frame(root, show_axes=False)
        self._bodies: dict[str, viser.FrameHandle] = {}  # node name -> handle
        self._body_specs: dict[str, _BodySpec] = {}
        self._geoms: dict[str, viser.SceneNodeHandle] = {}  # node name -> handle
        self._model: mujoco.MjModel | None = None
        self._body_nodes: tuple[str, ...] = ()
        self._node_by_body_name: dict[str, str] = {}
        self._handles_by_body: list[viser.FrameHandle | None] = []
        self._moving: IndexArray = np.zeros(0, dtype=np.intp)
        self._moving_parent: IndexArray = np.zeros(0, dtype=np.intp)
        self._row_of_body: list[int] = []
        self._nbody = 0
        self._alloc(0)
        self.rebuilds = 0
        self.rebuild(model)

    def _alloc(self, k: int) -> None:
        """Buffers for the ``k`` moving bodies' relative poses (one row each)."""
        self._local_pos = np.zeros((k, 3))
        self._local_quat = np.zeros((k, 4))
        self._sent_pos = np.full((k, 3), np.nan)
        self._sent_quat = np.full((k, 4), np.nan)
        self._dpos = np.empty((k, 3))
        self._dquat = np.empty((k, 4))
        self._pos_moved: npt.NDArray[np.bool_] = np.zeros(k, dtype=bool)
        self._quat_moved: npt.NDArray[np.bool_] = np.zeros(k, dtype=bool)

    # -- what is in the scene ------------------------------------------------------

    @property
    def model(self) -> mujoco.MjModel:
        """The model drawn now (compare with ``is`` to detect a task change)."""
        assert self._model is not None
        return self._model

    @property
    def fast_poses(self) -> bool:
        """Whether poses go out through the direct message path."""
        return self._writer.fast

    @property
    def body_nodes(self) -> tuple[str, ...]:
        """The frame node name of each body, indexed by body id."""
        return self._body_nodes

    def body_node(self, body: str) -> str:
        """The frame node name of the MuJoCo body named ``body``.

        Raises KeyError (listing the bodies there are) for an unknown name.
        """
        try:
            return self._node_by_body_name[body]
        except KeyError:
            known = ", ".join(sorted(self._node_by_body_name))
            raise KeyError(f"no body {body!r} in the model drawn; bodies: {known}") from None

    @property
    def geom_nodes(self) -> tuple[str, ...]:
        """The node names of every drawn geom."""
        return tuple(self._geoms)

    def node_names(self) -> tuple[str, ...]:
        """Every node this scene made: the root, body frames and geoms."""
        return (self.root, *self._bodies, *self._geoms)

    # -- building ------------------------------------------------------------------

    @contextmanager
    def _atomic(self) -> Iterator[None]:
        with self._target.atomic():
            yield

    def _visual_geoms(self, model: mujoco.MjModel, body: int) -> list[int]:
        start, num = int(model.body_geomadr[body]), int(model.body_geomnum[body])
        if start < 0:
            return []
        return [
            g
            for g in range(start, start + num)
            if int(model.geom_group[g]) in self.groups and float(model.geom_rgba[g][3]) > 0.0
        ]

    def _layout(self, model: mujoco.MjModel) -> tuple[list[str], dict[str, _BodySpec]]:
        """Each body's node name (by id) and what is drawn for it (by node name)."""
        segs = [node_name(model.body(b).name, f"body{b}") for b in range(model.nbody)]
        nodes: list[str] = []
        for b in range(model.nbody):
            parent = int(model.body_parentid[b])
            base = self.root if b == 0 or parent == 0 else nodes[parent]
            nodes.append(f"{base}/{segs[b]}")
        children: dict[int, set[str]] = {}
        for b in range(1, model.nbody):
            children.setdefault(int(model.body_parentid[b]), set()).add(segs[b])
        specs: dict[str, _BodySpec] = {}
        for b in range(model.nbody):
            geoms = []
            for g in self._visual_geoms(model, b):
                spec = _geom_spec(model, g)
                if spec.name in children.get(b, ()):  # a geom named like a child body
                    spec = replace(spec, name=f"{spec.name}.geom")
                geoms.append(spec)
            fixed = b == 0 or (int(model.body_jntnum[b]) == 0 and int(model.body_mocapid[b]) < 0)
            specs[nodes[b]] = _BodySpec(
                fixed=fixed,
                pos=_rounded(model.body_pos[b]) if b else (0.0, 0.0, 0.0),
                quat=_rounded(model.body_quat[b]) if b else (1.0, 0.0, 0.0, 0.0),
                geoms=tuple(geoms),
            )
        return nodes, specs

    def rebuild(self, model: mujoco.MjModel) -> None:
        """Draw ``model`` instead of the current one (a task change), in one batch.

        Bodies whose node (path), geoms and ancestors are unchanged keep their
        nodes (the robot, between tasks), so clients are not sent its meshes
        again; the others are removed and built anew. Every pose is re-sent at the
        next update.
        """
        nodes, specs = self._layout(model)
        removed = added = 0
        with self._atomic():
            # Parents before children: removing a node removes its subtree.
            for name in sorted(self._bodies, key=lambda n: n.count("/")):
                if name in self._bodies and specs.get(name) != self._body_specs.get(name):
                    self._remove_subtree(name)
                    removed += 1
            for name in nodes:  # body ids are in tree order: parents first
                if name not in self._bodies:
                    self._add_body(model, name, specs[name])
                    added += 1
        self._model = model
        self._body_nodes = tuple(nodes)
        self._node_by_body_name = {model.body(b).name: nodes[b] for b in range(model.nbody)}
        self._handles_by_body = [self._bodies.get(n) for n in nodes]
        # Bodies that can move relative to their parent: those with joints, and mocap
        # bodies. The others (the world, the arm's base, the gripper's base and pads)
        # were placed once, when built.
        moving = [b for b in range(model.nbody) if not specs[nodes[b]].fixed]
        self._moving = np.asarray(moving, dtype=np.intp)
        self._moving_parent = np.asarray(model.body_parentid, dtype=np.intp)[self._moving]
        self._row_of_body = [-1] * model.nbody
        for row, b in enumerate(moving):
            self._row_of_body[b] = row
        self._nbody = model.nbody
        self._alloc(len(moving))
        self.rebuilds += 1
        log.info(
            "scene %s: %d bodies (%d kept, %d subtree(s) removed, %d built), %d geoms drawn",
            self.root,
            model.nbody,
            model.nbody - added,
            removed,
            added,
            len(self._geoms),
        )

    def _remove_subtree(self, name: str) -> None:
        self._bodies[name].remove()  # viser removes the whole subtree
        prefix = name + "/"
        for registry in (self._bodies, self._body_specs, self._geoms):
            for key in [k for k in registry if k == name or k.startswith(prefix)]:
                del registry[key]

    def _add_body(self, model: mujoco.MjModel, name: str, body: _BodySpec) -> None:
        pose: dict[str, Any] = {"position": body.pos, "wxyz": body.quat} if body.fixed else {}
        self._bodies[name] = self._scene.add_frame(name, show_axes=False, **pose)
        self._body_specs[name] = body
        for spec in body.geoms:
            geom_name = f"{name}/{spec.name}"
            handle = self._add_geom(model, geom_name, spec)
            if handle is not None:
                self._geoms[geom_name] = handle

    def _add_geom(
        self, model: mujoco.MjModel, name: str, spec: _GeomSpec
    ) -> viser.SceneNodeHandle | None:
        build = _GEOM_BUILDERS.get(spec.kind)
        if build is None:
            log.debug("geom %s of type %d is not drawn", name, spec.kind)
            return None
        return build(self._scene, model, name, spec)

    def remove(self) -> None:
        """Remove every node of this scene."""
        with self._atomic():
            self._root_handle.remove()
        self._bodies.clear()
        self._body_specs.clear()
        self._geoms.clear()

    # -- poses ---------------------------------------------------------------------

    def changed_bodies(self, xpos: FloatArray, xquat: FloatArray) -> IndexArray:
        """Ids of the bodies whose pose relative to their parent moved since last sent.

        ``xpos`` (nbody, 3) in m and ``xquat`` (nbody, 4) (w, x, y, z): world poses.
        Computes the relative poses that :meth:`write_poses` then sends. Bodies with
        a non-finite pose are left out (never sent to a browser).
        """
        n = self._nbody
        if xpos.shape != (n, 3) or xquat.shape != (n, 4):
            raise ValueError(
                f"poses of shape {xpos.shape}/{xquat.shape} do not fit the model drawn "
                f"({n} bodies): rebuild() for the new model first"
            )
        lp, lq = _RELATIVE_POSES.get(self.model, xpos, xquat, self._moving, self._moving_parent)
        self._local_pos, self._local_quat = lp, lq
        dp, dq = self._dpos, self._dquat
        np.subtract(lp, self._sent_pos, out=dp)
        np.abs(dp, out=dp)
        np.subtract(lq, self._sent_quat, out=dq)
        np.abs(dq, out=dq)
        finite = np.isfinite(lp).all(axis=1) & np.isfinite(lq).all(axis=1)
        # "not <=" so that the NaN of a never-sent body counts as moved, but a
        # non-finite pose is never sent. Positions and orientations go separately:
        # a hinge at the body's origin (every arm joint) changes only the latter.
        pos_moved, quat_moved = self._pos_moved, self._quat_moved
        np.all(dp <= POSITION_TOL_M, axis=1, out=pos_moved)
        np.logical_not(pos_moved, out=pos_moved)
        pos_moved &= finite
        np.all(dq <= QUAT_TOL, axis=1, out=quat_moved)
        np.logical_not(quat_moved, out=quat_moved)
        quat_moved &= finite
        return self._moving[pos_moved | quat_moved]

    def write_poses(self, bodies: IndexArray) -> None:
        """Send what moved of the relative poses of ``bodies`` (ids, from :meth:`changed_bodies`).

        Call inside the owner's ``atomic()``.
        """
        writer = self._writer
        handles = self._handles_by_body
        rows = self._row_of_body
        lp, lq = self._local_pos, self._local_quat
        pos_moved, quat_moved = self._pos_moved, self._quat_moved
        sent_pos, sent_quat = self._sent_pos, self._sent_quat
        for b in bodies.tolist():
            r = rows[b]
            handle = handles[b]
            if pos_moved[r]:
                if handle is not None:
                    writer.position(handle, lp[r])
                sent_pos[r] = lp[r]
            if quat_moved[r]:
                if handle is not None:
                    writer.orientation(handle, lq[r])
                sent_quat[r] = lq[r]

    def update_poses(self, xpos: FloatArray, xquat: FloatArray) -> int:
        """Send the bodies that moved, as one batch; returns how many were sent."""
        bodies = self.changed_bodies(xpos, xquat)
        if bodies.size:
            with self._atomic():
                self.write_poses(bodies)
        return int(bodies.size)

    def update(self, data: mujoco.MjData) -> int:
        """Send every moved body's pose from ``data`` (its model must be the one drawn)."""
        return self.update_poses(data.xpos, data.xquat)


# -- one viser node per geom type --------------------------------------------------------

_GeomBuilder = Callable[[viser.SceneApi, mujoco.MjModel, str, _GeomSpec], viser.SceneNodeHandle]


def _look(spec: _GeomSpec) -> dict[str, Any]:
    """Colour, opacity and pose keywords shared by the geom builders."""
    r, g, b, a = spec.rgba
    return {
        "color": (r, g, b),
        "opacity": a if a < 1.0 else None,
        "position": spec.pos,
        "wxyz": spec.quat,
    }


def _mesh(s: viser.SceneApi, model: mujoco.MjModel, name: str, spec: _GeomSpec) -> Any:
    m = spec.mesh
    v0, nv = int(model.mesh_vertadr[m]), int(model.mesh_vertnum[m])
    f0, nf = int(model.mesh_faceadr[m]), int(model.mesh_facenum[m])
    vertices = model.mesh_vert[v0 : v0 + nv]
    faces = model.mesh_face[f0 : f0 + nf]
    return s.add_mesh_simple(name, vertices=vertices, faces=faces, **_look(spec))


def _box(s: viser.SceneApi, model: mujoco.MjModel, name: str, spec: _GeomSpec) -> Any:
    x, y, z = spec.size[:3]
    return s.add_box(name, dimensions=(2 * x, 2 * y, 2 * z), **_look(spec))


def _sphere(s: viser.SceneApi, model: mujoco.MjModel, name: str, spec: _GeomSpec) -> Any:
    return s.add_icosphere(name, radius=spec.size[0], **_look(spec))


def _ellipsoid(s: viser.SceneApi, model: mujoco.MjModel, name: str, spec: _GeomSpec) -> Any:
    x, y, z = spec.size[:3]
    return s.add_icosphere(name, radius=1.0, scale=(x, y, z), **_look(spec))


def _cylinder(s: viser.SceneApi, model: mujoco.MjModel, name: str, spec: _GeomSpec) -> Any:
    # viser's cylinder is along z, as MuJoCo's; MuJoCo's size is (radius, half height).
    return s.add_cylinder(name, radius=spec.size[0], height=2 * spec.size[1], **_look(spec))


def _capsule(s: viser.SceneApi, model: mujoco.MjModel, name: str, spec: _GeomSpec) -> Any:
    vertices, faces = capsule_mesh(spec.size[0], spec.size[1])
    return s.add_mesh_simple(name, vertices=vertices, faces=faces, **_look(spec))


def _plane(s: viser.SceneApi, model: mujoco.MjModel, name: str, spec: _GeomSpec) -> Any:
    """A floor: a grid on an opaque plane (MuJoCo size 0 means infinite)."""
    look = _look(spec)
    r, g, b = look.pop("color")
    opacity = look.pop("opacity")
    line = (min(1.0, r * 1.25 + 0.05), min(1.0, g * 1.25 + 0.05), min(1.0, b * 1.25 + 0.05))
    sx, sy = spec.size[0], spec.size[1]
    infinite = sx <= 0.0 or sy <= 0.0
    return s.add_grid(
        name,
        width=10.0 if infinite else 2 * sx,
        height=10.0 if infinite else 2 * sy,
        infinite_grid=infinite,
        cell_size=0.25,
        section_size=1.0,
        cell_color=line,
        section_color=line,
        plane_color=(r, g, b),
        plane_opacity=1.0 if opacity is None else opacity,
        **look,
    )


_GEOM_BUILDERS: dict[int, _GeomBuilder] = {
    int(_G.mjGEOM_MESH): _mesh,
    int(_G.mjGEOM_BOX): _box,
    int(_G.mjGEOM_SPHERE): _sphere,
    int(_G.mjGEOM_ELLIPSOID): _ellipsoid,
    int(_G.mjGEOM_CYLINDER): _cylinder,
    int(_G.mjGEOM_CAPSULE): _capsule,
    int(_G.mjGEOM_PLANE): _plane,
}
