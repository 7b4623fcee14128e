"""One snapshot of what the 3D views show, taken off the control thread."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np
import numpy.typing as npt

from backend.control.sample import Sample
from sim.scene_poses import ScenePoses

FloatArray = npt.NDArray[np.float64]

_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False


@dataclass(frozen=True, slots=True, eq=False)
class ViewFrame:
    """What both displays show at one instant; every vector in the base frame.

    ``model`` is the compiled MuJoCo model the poses belong to (a new object means
    a new task: the displays rebuild). ``xpos`` (nbody, 3) in m and ``xquat``
    (nbody, 4) as (w, x, y, z) are the bodies' world poses. ``alpha`` is the
    assistance level in [0, 1] (NaN when unknown); ``show_alpha`` whether the
    participant sees it. ``p_tcp`` and ``p_goal`` (3,) in m; ``a_user``,
    ``a_robot`` and ``a_out`` (3,) TCP velocities in m/s (the experimenter's
    arrows). ``goal_posterior`` (3,) and ``goal_candidates`` (3, 3) in m are goal
    inference's belief and candidates, NaN where unused: the experimenter's view
    draws them, the participant's never. Treat the arrays as read-only.
    """

    model: Any  # mujoco.MjModel (untyped module)
    xpos: FloatArray
    xquat: FloatArray
    alpha: float
    show_alpha: bool
    p_tcp: FloatArray
    p_goal: FloatArray
    a_user: FloatArray
    a_robot: FloatArray
    a_out: FloatArray
    goal_posterior: FloatArray = field(default_factory=lambda: np.full(3, math.nan))
    goal_candidates: FloatArray = field(default_factory=lambda: np.full((3, 3), math.nan))


def padded_belief(
    posterior: tuple[float, ...], candidates: npt.ArrayLike | None
) -> tuple[FloatArray, FloatArray]:
    """Goal inference's posterior (3,) and candidates (3, 3), NaN-padded to three goals."""
    post = np.full(3, math.nan)
    cands = np.full((3, 3), math.nan)
    if candidates is not None and posterior:
        c = np.asarray(candidates, dtype=float).reshape(-1, 3)[:3]
        n = min(len(c), len(posterior), 3)
        post[:n] = posterior[:n]
        cands[:n] = c[:n]
    return post, cands


def frame_from_scene(
    model: Any,
    scene: ScenePoses,
    sample: Sample | None,
    p_goal: npt.ArrayLike | None,
    show_alpha: bool,
    goal_candidates: npt.ArrayLike | None = None,
) -> ViewFrame:
    """A :class:`ViewFrame` of a robot's ``scene`` (``model`` its task's) and tick ``sample``.

    Without a sample (no tick yet) alpha is NaN, the TCP is the scene's and the
    arrows are zero. ``p_goal`` None means no goal (NaN: the marker is hidden).
    ``goal_candidates`` (n, 3) in m are goal inference's candidates (None: off).
    """
    goal = np.full(3, math.nan) if p_goal is None else np.array(p_goal, dtype=float).reshape(3)
    if sample is None:
        return ViewFrame(
            model=model,
            xpos=scene.xpos_base_m,
            xquat=scene.xquat_base,
            alpha=math.nan,
            show_alpha=bool(show_alpha),
            p_tcp=scene.p_tcp_base_m,
            p_goal=goal,
            a_user=_ZERO3,
            a_robot=_ZERO3,
            a_out=_ZERO3,
        )
    # The sample's arrays are never mutated (the loop replaces samples), so no copies.
    posterior, candidates = padded_belief(sample.goal_posterior, goal_candidates)
    return ViewFrame(
        model=model,
        xpos=scene.xpos_base_m,
        xquat=scene.xquat_base,
        alpha=float(sample.alpha),
        show_alpha=bool(show_alpha),
        p_tcp=sample.p_tcp,
        p_goal=goal,
        a_user=sample.a_user,
        a_robot=sample.a_robot,
        a_out=sample.a_out,
        goal_posterior=posterior,
        goal_candidates=candidates,
    )


def frame_from_twin(
    twin: Any,
    sample: Sample | None,
    p_goal: npt.ArrayLike | None,
    show_alpha: bool,
    goal_candidates: npt.ArrayLike | None = None,
) -> ViewFrame:
    """A :class:`ViewFrame` of a ``sim.twin.Twin`` now, with the control tick ``sample``.

    Safe to call from any thread: it only reads. The model is taken from the data
    object itself (``data.model``), so the pair is consistent even if the twin
    switches task meanwhile. The poses are copies; since the control thread may be
    inside a physics step while they are copied, a frame can mix poses up to one
    timestep (2 ms) apart, which no one can see. Otherwise as :func:`frame_from_scene`.
    """
    data: mujoco.MjData = twin.data
    scene = ScenePoses(twin.task, data.xpos.copy(), data.xquat.copy(), twin.tcp_position())
    return frame_from_scene(data.model, scene, sample, p_goal, show_alpha, goal_candidates)
