"""Joystick and keyboard mappings, and the input record's validation."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from backend.inputs.adversarial import unchecked_input_state
from backend.inputs.joystick import apply_deadzone, joystick_to_velocity, velocity_to_joystick
from backend.inputs.keyboard import KeyboardInput
from backend.inputs.state import InputState, InvalidInputError, LatestInput, input_problem

axis = st.floats(-1.0, 1.0)


def state(x: float = 0.0, y: float = 0.0, twist: float = 0.0, **kw: object) -> InputState:
    base: dict[str, object] = {"grasp": False, "alpha": 0.5, "t_read": 0.0}
    base.update(kw)
    return InputState(x=x, y=y, twist=twist, **base)  # type: ignore[arg-type]


@given(axis, st.floats(0.0, 0.5))
def test_deadzone_is_zero_inside_and_continuous_at_its_edge(a: float, dz: float):
    out = apply_deadzone(a, dz)
    assert -1.0 <= out <= 1.0
    if abs(a) <= dz:
        assert out == 0.0
    else:
        assert math.copysign(1.0, out) == math.copysign(1.0, a)
        assert abs(out) == pytest.approx((abs(a) - dz) / (1 - dz))


def test_paper_axis_mapping():
    """Forward/back -> x, left/right -> y (left positive), twist -> z."""
    assert np.allclose(joystick_to_velocity(state(y=1.0)), [0.1, 0, 0])
    assert np.allclose(joystick_to_velocity(state(y=-1.0)), [-0.1, 0, 0])
    assert np.allclose(joystick_to_velocity(state(x=-1.0)), [0, 0.1, 0])
    assert np.allclose(joystick_to_velocity(state(x=1.0)), [0, -0.1, 0])
    assert np.allclose(joystick_to_velocity(state(twist=1.0)), [0, 0, 0.1])
    assert np.all(joystick_to_velocity(state(x=0.09, y=-0.1, twist=0.05)) == 0.0)


@given(axis, axis, axis, st.floats(0.01, 1.0))
def test_user_speed_never_exceeds_v_max(x: float, y: float, twist: float, v_max: float):
    v = joystick_to_velocity(state(x, y, twist), v_max=v_max)
    assert np.linalg.norm(v) <= v_max * (1 + 1e-12)


@given(st.tuples(axis, axis, axis).map(lambda t: 0.1 * np.array(t)))
def test_velocity_to_joystick_inverts_the_mapping(v: np.ndarray):
    x, y, twist = velocity_to_joystick(v)
    back = joystick_to_velocity(state(x, y, twist))
    if np.linalg.norm(v) <= 0.1:
        assert np.allclose(back, v, atol=1e-12)
    else:
        assert np.allclose(back / np.linalg.norm(back), v / np.linalg.norm(v), atol=1e-9)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("x", 1.5),
        ("y", -1.01),
        ("twist", math.nan),
        ("x", math.inf),
        ("alpha", 1.2),
        ("alpha", -0.1),
        ("alpha", math.nan),
        ("grasp", 1),
        ("t_read", math.inf),
        ("y", "0.3"),
        ("x", True),
        ("alpha", False),
    ],
)
def test_invalid_input_is_refused_with_its_field_named(field: str, value: object):
    with pytest.raises(InvalidInputError, match=field):
        state(**{field: value})


def test_latest_input_keeps_only_the_newest():
    box = LatestInput()
    assert box.read(0.0) is None
    box.put(state(t_read=1.0))
    box.put(state(x=0.5, t_read=2.0))
    latest = box.read(3.0)
    assert latest is not None
    assert latest.x == 0.5


def test_keyboard_mapping():
    kb = KeyboardInput(alpha=0.5)
    assert kb.read(0.0) is None
    kb.key_down("ArrowUp", 0.0)
    kb.key_down("A", 0.01)  # upper case counts as the same key
    s = kb.read(0.02)
    assert s is not None
    assert (s.x, s.y, s.twist, s.grasp) == (-1.0, 1.0, 0.0, False)
    assert np.allclose(joystick_to_velocity(s) / 0.1, np.array([1, 1, 0]) / math.sqrt(2))
    kb.key_down("d", 0.03)  # opposite keys cancel
    kb.key_down("q", 0.03)
    kb.key_down(" ", 0.04)
    s = kb.read(0.05)
    assert s is not None
    assert (s.x, s.twist, s.grasp, s.t_read) == (0.0, 1.0, True, 0.04)
    for _ in range(20):
        kb.key_down("]", 0.06)
    assert kb.read(0.0).alpha == 1.0  # type: ignore[union-attr]
    for _ in range(3):
        kb.key_down("[", 0.07)
    assert kb.read(0.0).alpha == pytest.approx(0.85)  # type: ignore[union-attr]
    for key in ("ArrowUp", "a", "d", "q", " "):
        kb.key_up(key, 0.08)
    s = kb.read(0.09)
    assert s is not None
    assert (s.x, s.y, s.twist, s.grasp) == (0.0, 0.0, 0.0, False)


def test_keyboard_refresh_restamps():
    kb = KeyboardInput()
    kb.key_down("e", 1.0)
    kb.refresh(1.5)
    s = kb.read(1.5)
    assert s is not None
    assert (s.twist, s.t_read) == (-1.0, 1.5)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("deadzone", [0.0, 0.1])
def test_deadzone_maps_a_non_finite_axis_to_no_motion(value: float, deadzone: float):
    """A NaN or infinite axis is never full deflection (NaN used to come out as +-1)."""
    assert apply_deadzone(value, deadzone) == 0.0


def test_an_input_state_built_around_its_constructor_is_found_invalid():
    valid = state(x=0.5, t_read=1.0)
    assert input_problem(valid) is None
    assert input_problem(copy.copy(valid)) is None
    assert "InputState" in str(input_problem({"x": 0.0}))
    for field, value in [
        ("x", math.nan),
        ("twist", math.inf),
        ("alpha", math.nan),
        ("grasp", "yes"),
        ("t_read", math.nan),
    ]:
        fields = {"x": 0.0, "y": 0.0, "twist": 0.0, "grasp": False, "alpha": 0.5, "t_read": 0.0}
        fields[field] = value
        bad = unchecked_input_state(**fields)  # type: ignore[arg-type]
        assert type(bad) is InputState
        assert field in str(input_problem(bad))
