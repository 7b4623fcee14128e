"""Sample builders and database helpers shared by the storage tests."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from sqlalchemy import Engine, func, select

from backend.control.sample import Sample
from backend.storage.models import SampleRow
from backend.storage.repository import Repository

#: Doubles that are hard to print and read back exactly.
AWKWARD_FLOATS = (
    0.1,
    1.0 / 3.0,
    math.pi,
    -math.e,
    5e-324,  # smallest subnormal
    2.2250738585072014e-308,  # smallest normal
    1.7976931348623157e308,  # largest
    -1e-300,
    123456789.12345679,
    0.30000000000000004,
    1e16,
    -2.5,
)


def make_sample(tick: int, rng: np.random.Generator | None = None, **overrides: Any) -> Sample:
    """A plausible sample at ``tick`` (500 Hz) with random full-precision vectors."""
    rng = rng or np.random.default_rng(tick)
    fields: dict[str, Any] = {
        "tick": tick,
        "t": tick * 0.002,
        "alpha": 0.5,
        "joy_x": float(rng.uniform(-1, 1)),
        "joy_y": float(rng.uniform(-1, 1)),
        "joy_twist": float(rng.uniform(-1, 1)),
        "grasp_button": bool(tick % 7 == 0),
        "input_age": float(rng.uniform(0, 0.02)),
        "a_user": rng.standard_normal(3),
        "a_robot": rng.standard_normal(3),
        "a_out": rng.standard_normal(3),
        "v_sent": rng.standard_normal(3),
        "v_measured": rng.standard_normal(3),
        "theta_d": float(rng.uniform(0, math.pi)),
        "p_tcp": rng.standard_normal(3),
        "quat_tcp": rng.standard_normal(4),
        "q": rng.standard_normal(7),
        "dq": rng.standard_normal(7),
        "gripper_opening": float(rng.uniform(0, 0.085)),
        "grasp_phase": "idle",
        "stale_input": bool(tick % 5 == 0),
        "speed_limited": bool(tick % 3 == 0),
        "workspace_limited": False,
        "goal_limited": bool(tick % 2 == 0),
    }
    fields.update(overrides)
    return Sample(**fields)


def new_trial(engine: Engine, **overrides: Any) -> int:
    """A running trial with plausible settings; its id."""
    args: dict[str, Any] = {
        "task": "cylinder",
        "goal": "far",
        "alpha_mode": "dial",
        "alpha_initial": 0.5,
        "control_rate_hz": 500.0,
        "robot": "twin",
        "settings": {"v_max": 0.1},
    }
    args.update(overrides)
    return Repository(engine).create_trial(**args)


def count_samples(engine: Engine, trial_id: int | None = None) -> int:
    """Committed samples (of one trial, or all)."""
    stmt = select(func.count()).select_from(SampleRow)
    if trial_id is not None:
        stmt = stmt.where(SampleRow.trial_id == trial_id)
    with engine.connect() as conn:
        return int(conn.execute(stmt).scalar_one())
