"""Flattening a ``Sample`` into a ``samples`` row, and back.

``sample_rows`` (``sample_row`` for one) is what the writer thread runs for every
sample; it is kept lean (one loop with its lookups hoisted, a ``tolist`` per
vector, one tuple built, one finiteness check on a sum) because it bounds how
many samples per second one writer can store.
Non-finite floats become None (NULL); see ``backend.storage.models``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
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


#: The posterior's NULL padding by the number of goals (0 to 3).
_POSTERIOR_PADS = tuple(_NO_POSTERIOR[n:] for n in range(_N_GOALS + 1))


def sample_row(trial_id: int, s: Sample, flags: tuple[Any, Any] = BOOL_FLAGS) -> tuple[Any, ...]:
    """The ``samples`` row of ``s`` in ``SAMPLE_COLUMNS`` order (NaN and ±inf as None).

    ``theta_d`` NaN (undefined angle) and ``input_age`` inf (no input) are the
    expected non-finite values; any other non-finite float also becomes None.
    The flag columns are ``flags[0]`` (false) or ``flags[1]`` (true): ``BOOL_FLAGS``,
    or ``INT_FLAGS`` for SQLite. Raises ValueError on wrongly shaped vectors or a
    posterior over more than three goals. ``sample_rows`` does the same for many.
    """
    return sample_rows(((trial_id, s),), flags)[0]


def sample_rows(
    items: Iterable[tuple[int, Sample]],
    flags: tuple[Any, Any] = BOOL_FLAGS,
    on_error: Callable[[tuple[int, Sample], Exception], None] | None = None,
) -> list[tuple[Any, ...]]:
    """The rows of ``(trial_id, sample)`` pairs, in order: ``sample_row`` of each.

    A sample ``sample_row`` refuses raises here, unless ``on_error`` is given: then
    ``on_error(item, exc)`` is called and the sample left out. This is what the writer
    thread runs for every sample: one loop with its lookups hoisted, the flags chosen
    without a call, one tuple built, one sum to tell whether any float is NaN or
    infinite (a false alarm from an overflowing sum only costs the slow path, which
    is exact).
    """
    rows: list[tuple[Any, ...]] = []
    append = rows.append
    isfinite = math.isfinite
    f0, f1 = flags
    pads = _POSTERIOR_PADS
    vec, body, measured = _VEC, _BODY, _MEASURED
    for item in items:
        try:
            trial_id, s = item
            t = float(s.t)
            alpha = float(s.alpha)
            jx, jy, jt = float(s.joy_x), float(s.joy_y), float(s.joy_twist)
            age = float(s.input_age)
            theta = float(s.theta_d)
            alpha_used = alpha if s.alpha_used is None else float(s.alpha_used)
            posterior = tuple(map(float, s.goal_posterior))
            if len(posterior) > _N_GOALS:
                raise ValueError(
                    f"sample {s.tick} has a posterior over {len(posterior)} goals; "
                    f"at most {_N_GOALS}"
                )
            inferred = s.goal_inferred
            p_object, quat_object = s.p_object, s.quat_object
            if p_object is None or quat_object is None:
                object_pose: Any = _NO_OBJECT
                object_sum = 0.0
            else:
                object_pose = p_object.tolist() + quat_object.tolist()
                object_sum = sum(object_pose)
            row = (
                trial_id,
                int(s.tick),
                t,
                alpha,
                jx,
                jy,
                jt,
                f1 if s.grasp_button else f0,
                age if isfinite(age) else None,
                *s.a_user.tolist(),
                *s.a_robot.tolist(),
                *s.a_out.tolist(),
                *s.v_sent.tolist(),
                theta if isfinite(theta) else None,
                *s.p_tcp.tolist(),
                *s.quat_tcp.tolist(),
                *s.q.tolist(),
                *s.dq.tolist(),
                float(s.gripper_opening),
                str(s.grasp_phase),
                f1 if s.stale_input else f0,
                f1 if s.speed_limited else f0,
                f1 if s.workspace_limited else f0,
                f1 if s.goal_limited else f0,
                f1 if s.estop else f0,
                f1 if s.before_start else f0,
                *s.v_measured.tolist(),
                alpha_used,
                f1 if s.alpha_capped else f0,
                *posterior,
                *pads[len(posterior)],
                None if inferred is None else int(inferred) + 1,
                *object_pose,
            )
            if len(row) != _N_COLUMNS:
                raise ValueError(
                    f"sample {s.tick} has wrongly shaped vectors: {len(row)} values for "
                    f"{_N_COLUMNS} columns"
                )
            if isfinite(
                t
                + alpha
                + jx
                + jy
                + jt
                + alpha_used
                + sum(posterior)
                + sum(row[vec])
                + sum(row[body])
                + sum(row[measured])
                + object_sum
            ):
                append(row)
            else:
                append(
                    tuple(
                        _finite_or_none(v) if i in _FLOAT_COLUMNS and v is not None else v
                        for i, v in enumerate(row)
                    )
                )
        except Exception as exc:
            if on_error is None:
                raise
            on_error(item, exc)
    return rows
