"""Flattening a ``Sample`` into a ``samples`` row, and back.

``sample_row`` is what the writer thread runs for every sample; it is kept
lean (a ``tolist`` per vector, one finiteness check on a sum)
because it bounds how many samples per second one writer can store.
Non-finite floats become None (NULL); see ``backend.storage.models``.
"""

from __future__ import annotations

import math
from typing import Any

from backend.control.sample import Sample
from backend.storage.models import SAMPLE_COLUMNS

#: Index of every float column in a row tuple (for the slow path that maps non-finite to None).
_FLOAT_COLUMNS = frozenset(
    i
    for i, name in enumerate(SAMPLE_COLUMNS)
    if name
    not in (
        "trial_id",
        "tick",
        "grasp_button",
        "grasp_phase",
        "stale_input",
        "speed_limited",
        "workspace_limited",
        "goal_limited",
        "estop",
        "before_start",
        "alpha_capped",
        "goal_inferred",
    )
)


_N_COLUMNS = len(SAMPLE_COLUMNS)
#: The four velocity vectors (12 floats) and the arm's state (p, quat, q, dq, gripper: 22 floats).
_VEC = slice(SAMPLE_COLUMNS.index("a_user_x"), SAMPLE_COLUMNS.index("v_sent_z") + 1)
_BODY = slice(SAMPLE_COLUMNS.index("p_tcp_x"), SAMPLE_COLUMNS.index("gripper_opening") + 1)
#: The measured TCP velocity (3 floats), appended by migration 0005.
_MEASURED = slice(SAMPLE_COLUMNS.index("v_measured_x"), SAMPLE_COLUMNS.index("v_measured_z") + 1)
#: The object's pose (7 floats), appended by migration 0007: the last columns.
_OBJECT_COLUMNS = (
    "object_x",
    "object_y",
    "object_z",
    "object_quat_w",
    "object_quat_x",
    "object_quat_y",
    "object_quat_z",
)
_NO_OBJECT = (None,) * len(_OBJECT_COLUMNS)
#: The assistance's columns, appended by migration 0006 (before the object's).
_ASSIST_FIRST = SAMPLE_COLUMNS.index("alpha_used")
assert _MEASURED.stop == _ASSIST_FIRST
assert SAMPLE_COLUMNS[_ASSIST_FIRST:] == (
    "alpha_used",
    "alpha_capped",
    "goal_posterior_1",
    "goal_posterior_2",
    "goal_posterior_3",
    "goal_inferred",
    *_OBJECT_COLUMNS,
)
#: Goal inference's posterior columns (one per candidate, NULL beyond the trial's count).
_N_GOALS = 3
_NO_POSTERIOR = (None,) * _N_GOALS
assert _VEC.stop == SAMPLE_COLUMNS.index("theta_d")


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


#: How ``sample_row`` writes the flag columns: as bools (any driver), or as the integers 0
#: and 1 (SQLite stores a bool as that integer anyway, but its Python driver binds a bool
#: through its adapter lookup, an int directly: the 8 flags of a row cost about 5 us more).
BOOL_FLAGS: tuple[Any, Any] = (False, True)
INT_FLAGS: tuple[Any, Any] = (0, 1)


def sample_row(trial_id: int, s: Sample, flags: tuple[Any, Any] = BOOL_FLAGS) -> tuple[Any, ...]:
    """The ``samples`` row of ``s`` in ``SAMPLE_COLUMNS`` order (NaN and ±inf as None).

    ``theta_d`` NaN (undefined angle) and ``input_age`` inf (no input) are the
    expected non-finite values; any other non-finite float also becomes None.
    The flag columns are ``flags[0]`` (false) or ``flags[1]`` (true): ``BOOL_FLAGS``,
    or ``INT_FLAGS`` for SQLite.
    """
    t = float(s.t)
    alpha = float(s.alpha)
    jx, jy, jt = float(s.joy_x), float(s.joy_y), float(s.joy_twist)
    theta = float(s.theta_d)
    age = float(s.input_age)
    alpha_used = alpha if s.alpha_used is None else float(s.alpha_used)
    posterior = list(map(float, s.goal_posterior))  # (no comprehension's frame per row)
    if len(posterior) > _N_GOALS:
        raise ValueError(
            f"sample {s.tick} has a posterior over {len(posterior)} goals; at most {_N_GOALS}"
        )
    goal_inferred = None if s.goal_inferred is None else int(s.goal_inferred) + 1
    if s.p_object is None or s.quat_object is None:
        object_pose: tuple[Any, ...] = _NO_OBJECT
        object_sum = 0.0
    else:
        object_pose = (*s.p_object.tolist(), *s.quat_object.tolist())
        object_sum = sum(object_pose)
    row = (
        trial_id,
        int(s.tick),
        t,
        alpha,
        jx,
        jy,
        jt,
        flags[bool(s.grasp_button)],
        age if math.isfinite(age) else None,
        *s.a_user.tolist(),
        *s.a_robot.tolist(),
        *s.a_out.tolist(),
        *s.v_sent.tolist(),
        theta if math.isfinite(theta) else None,
        *s.p_tcp.tolist(),
        *s.quat_tcp.tolist(),
        *s.q.tolist(),
        *s.dq.tolist(),
        float(s.gripper_opening),
        str(s.grasp_phase),
        flags[bool(s.stale_input)],
        flags[bool(s.speed_limited)],
        flags[bool(s.workspace_limited)],
        flags[bool(s.goal_limited)],
        flags[bool(s.estop)],
        flags[bool(s.before_start)],
        *s.v_measured.tolist(),
        alpha_used,
        flags[bool(s.alpha_capped)],
        *posterior,
        *_NO_POSTERIOR[len(posterior) :],
        goal_inferred,
        *object_pose,
    )
    if len(row) != _N_COLUMNS:
        raise ValueError(
            f"sample {s.tick} has wrongly shaped vectors: {len(row)} values for "
            f"{_N_COLUMNS} columns"
        )
    # One sum tells whether any value is NaN or infinite (a false alarm from an
    # overflowing sum only costs the slow path, which is exact).
    if math.isfinite(
        t
        + alpha
        + jx
        + jy
        + jt
        + alpha_used
        + sum(posterior)
        + sum(row[_VEC])
        + sum(row[_BODY])
        + sum(row[_MEASURED])
        + object_sum
    ):
        return row
    return tuple(
        _finite_or_none(v) if i in _FLOAT_COLUMNS and v is not None else v
        for i, v in enumerate(row)
    )
