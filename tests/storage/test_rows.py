"""``sample_row`` / ``sample_rows`` against a straightforward flattening, on random samples."""

from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.control.sample import Sample
from backend.storage.models import SAMPLE_COLUMNS
from backend.storage.rows import BOOL_FLAGS, INT_FLAGS, sample_row, sample_rows

_FLAG_FIELDS = (
    "stale_input",
    "speed_limited",
    "workspace_limited",
    "goal_limited",
    "estop",
    "before_start",
)


def _reference(trial_id: int, s: Sample, flags: tuple[Any, Any]) -> tuple[Any, ...]:
    """The row spelled out column by column, as the schema documents it."""

    def fin(x: Any) -> float | None:
        x = float(x)
        return x if math.isfinite(x) else None

    posterior = [float(p) for p in s.goal_posterior]
    if len(posterior) > 3:
        raise ValueError("more than three goals")
    values: dict[str, Any] = {
        "trial_id": trial_id,
        "tick": int(s.tick),
        "t": fin(s.t),
        "alpha": fin(s.alpha),
        "joy_x": fin(s.joy_x),
        "joy_y": fin(s.joy_y),
        "joy_twist": fin(s.joy_twist),
        "grasp_button": flags[bool(s.grasp_button)],
        "input_age": fin(s.input_age),
        "theta_d": fin(s.theta_d),
        "gripper_opening": fin(s.gripper_opening),
        "grasp_phase": str(s.grasp_phase),
        "alpha_used": fin(s.alpha if s.alpha_used is None else s.alpha_used),
        "alpha_capped": flags[bool(s.alpha_capped)],
        "goal_inferred": None if s.goal_inferred is None else int(s.goal_inferred) + 1,
    }
    for name in _FLAG_FIELDS:
        values[name] = flags[bool(getattr(s, name))]
    for k in range(3):
        values[f"goal_posterior_{k + 1}"] = fin(posterior[k]) if k < len(posterior) else None
    vectors = {
        "a_user": ("a_user_x", "a_user_y", "a_user_z"),
        "a_robot": ("a_robot_x", "a_robot_y", "a_robot_z"),
        "a_out": ("a_out_x", "a_out_y", "a_out_z"),
        "v_sent": ("v_sent_x", "v_sent_y", "v_sent_z"),
        "v_measured": ("v_measured_x", "v_measured_y", "v_measured_z"),
        "p_tcp": ("p_tcp_x", "p_tcp_y", "p_tcp_z"),
        "quat_tcp": ("quat_tcp_w", "quat_tcp_x", "quat_tcp_y", "quat_tcp_z"),
        "q": tuple(f"q{j}" for j in range(1, 8)),
        "dq": tuple(f"dq{j}" for j in range(1, 8)),
        "p_object": ("object_x", "object_y", "object_z"),
        "quat_object": ("object_quat_w", "object_quat_x", "object_quat_y", "object_quat_z"),
    }
    no_object = s.p_object is None or s.quat_object is None
    for field, names in vectors.items():
        v = getattr(s, field)
        if field in ("p_object", "quat_object") and no_object:
            values.update(dict.fromkeys(names, None))
            continue
        if v.shape != (len(names),):
            raise ValueError(f"{field} has shape {v.shape}")
        values.update({n: fin(x) for n, x in zip(names, v.tolist(), strict=True)})
    return tuple(values[c] for c in SAMPLE_COLUMNS)


def _bits(row: tuple[Any, ...]) -> list[Any]:
    """A row with each float as its bits (so -0.0 differs from 0.0), types kept."""
    return [(type(v), struct.pack("<d", v) if isinstance(v, float) else v) for v in row]


_awkward = st.sampled_from(
    [math.nan, math.inf, -math.inf, 0.0, -0.0, 5e-324, 1.7976931348623157e308, -1e308]
)
_float = st.one_of(st.floats(-10, 10), _awkward)


def _vec(n: int, wrong: bool) -> st.SearchStrategy[np.ndarray]:
    sizes = st.sampled_from([n - 1, n + 1]) if wrong else st.just(n)
    return sizes.flatmap(lambda k: st.lists(_float, min_size=k, max_size=k)).map(
        lambda xs: np.array(xs, dtype=np.float64)
    )


@st.composite
def _samples(draw: st.DrawFn) -> Sample:
    wrong = draw(st.sampled_from([None, None, None, None, "a_user", "q", "p_object"]))
    bools = st.one_of(st.booleans(), st.booleans().map(np.bool_))
    p_object = draw(st.one_of(st.none(), _vec(3, wrong == "p_object")))
    return Sample(
        tick=draw(st.integers(0, 10**7)),
        t=draw(st.one_of(_float, st.integers(0, 5), _float.map(np.float64))),
        alpha=draw(_float),
        joy_x=draw(_float),
        joy_y=draw(_float),
        joy_twist=draw(_float),
        grasp_button=draw(bools),
        input_age=draw(_float),
        a_user=draw(_vec(3, wrong == "a_user")),
        a_robot=draw(_vec(3, False)),
        a_out=draw(_vec(3, False)),
        v_sent=draw(_vec(3, False)),
        v_measured=draw(_vec(3, False)),
        theta_d=draw(_float),
        p_tcp=draw(_vec(3, False)),
        quat_tcp=draw(_vec(4, False)),
        q=draw(_vec(7, wrong == "q")),
        dq=draw(_vec(7, False)),
        gripper_opening=draw(_float),
        grasp_phase=draw(st.sampled_from(["idle", "close", "lift"])),
        stale_input=draw(bools),
        speed_limited=draw(bools),
        workspace_limited=draw(bools),
        goal_limited=draw(bools),
        estop=draw(bools),
        before_start=draw(bools),
        alpha_used=draw(st.one_of(st.none(), _float, _float.map(np.float64))),
        alpha_capped=draw(bools),
        goal_posterior=tuple(draw(st.lists(_float, max_size=4))),
        goal_inferred=draw(st.one_of(st.none(), st.integers(0, 2))),
        p_object=p_object,
        quat_object=draw(st.one_of(st.none(), _vec(4, False))) if p_object is not None else None,
    )


@settings(max_examples=400, deadline=None)
@given(st.lists(_samples(), min_size=1, max_size=6), st.sampled_from([BOOL_FLAGS, INT_FLAGS]))
def test_rows_equal_the_straightforward_flattening_bit_for_bit(samples, flags):
    items = [(3 + i, s) for i, s in enumerate(samples)]
    refused: list[tuple[Any, Exception]] = []
    rows = sample_rows(items, flags, on_error=lambda item, exc: refused.append((item, exc)))
    kept = iter(rows)
    n_refused = 0
    for trial_id, s in items:
        try:
            want = _reference(trial_id, s, flags)
        except ValueError:
            with pytest.raises(ValueError):
                sample_row(trial_id, s, flags)
            assert refused[n_refused][0] == (trial_id, s)
            n_refused += 1
            continue
        assert _bits(sample_row(trial_id, s, flags)) == _bits(want)
        assert _bits(next(kept)) == _bits(want)
    assert next(kept, None) is None and n_refused == len(refused)


def test_sample_rows_raises_without_on_error():
    s = Sample(
        tick=1, t=0.0, alpha=0.5, joy_x=0.0, joy_y=0.0, joy_twist=0.0, grasp_button=False,
        input_age=0.0, a_user=np.zeros(2), a_robot=np.zeros(3), a_out=np.zeros(3),
        v_sent=np.zeros(3), v_measured=np.zeros(3), theta_d=0.0, p_tcp=np.zeros(3),
        quat_tcp=np.zeros(4), q=np.zeros(7), dq=np.zeros(7), gripper_opening=0.0,
        grasp_phase="idle", stale_input=False, speed_limited=False, workspace_limited=False,
        goal_limited=False,
    )  # fmt: skip
    with pytest.raises(ValueError, match="wrongly shaped"):
        sample_rows([(1, s)])
