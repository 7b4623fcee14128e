"""Raw device values to axes and dial: ranges, flat band, encoder steps and wrap."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.inputs.axes import AxisRange, EncoderDial, scale_centered, scale_unit

STICK = AxisRange(0, 1023, 64)  # the Extreme 3D Pro's x and y
TWIST = AxisRange(0, 255, 16)


def test_extreme_3d_pro_ranges_map_ends_to_full_deflection():
    assert scale_centered(0, STICK) == -1.0
    assert scale_centered(1023, STICK) == 1.0
    assert scale_centered(511, STICK) == 0.0  # the centre is 511.5: inside the flat band
    assert scale_centered(0, TWIST) == -1.0
    assert scale_centered(255, TWIST) == 1.0
    assert scale_unit(0, TWIST) == 0.0
    assert scale_unit(255, TWIST) == 1.0


def test_the_flat_band_is_rest_and_motion_starts_at_its_edge():
    centre = 511.5
    assert scale_centered(int(centre + 64), STICK) == 0.0
    just_out = scale_centered(int(centre + 66), STICK)
    assert 0.0 < just_out < 0.01


@settings(deadline=None)  # no timing in pass/fail: the machine may be busy
@given(
    st.integers(-5000, 5000), st.integers(-1000, 1000), st.integers(1, 4000), st.integers(0, 3000)
)
def test_centered_is_in_range_monotonic_and_odd(raw, minimum, span, flat):
    axis = AxisRange(minimum, minimum + span, flat)
    value = scale_centered(raw, axis)
    assert -1.0 <= value <= 1.0
    assert scale_centered(raw + 1, axis) >= value
    # mirrored about the centre: the same magnitude with the opposite sign
    mirrored = 2 * minimum + span - raw
    assert scale_centered(mirrored, axis) == pytest.approx(-value, abs=1e-12)


@settings(deadline=None)  # no timing in pass/fail: the machine may be busy
@given(st.integers(-5000, 5000), st.integers(-1000, 1000), st.integers(1, 4000))
def test_unit_is_in_range_and_monotonic(raw, minimum, span):
    axis = AxisRange(minimum, minimum + span)
    assert 0.0 <= scale_unit(raw, axis) <= 1.0
    assert scale_unit(raw + 1, axis) >= scale_unit(raw, axis)


def test_bad_ranges_are_refused():
    with pytest.raises(ValueError, match="maximum"):
        AxisRange(10, 10)
    with pytest.raises(ValueError, match="flat"):
        AxisRange(0, 10, -1)
    with pytest.raises(ValueError, match="steps_full_range"):
        EncoderDial(0)


def test_encoder_steps_span_the_range_and_stop_at_the_ends_without_banking():
    dial = EncoderDial(100, alpha=0.5)
    for _ in range(10):
        dial.report(1)
    assert dial.alpha == pytest.approx(0.6)
    dial.report(500)  # far past the end
    assert dial.alpha == 1.0
    dial.report(-1)  # turning back moves it at once
    assert dial.alpha == pytest.approx(0.99)


def test_a_wrapping_counter_steps_the_short_way_round():
    dial = EncoderDial(20, modulus=256, alpha=0.5)
    assert dial.report(254) == 0.5  # the first report only says where the counter is
    dial.report(255)
    dial.report(0)  # 255 -> 0 is one step forward, not 255 back
    dial.report(1)
    assert dial.alpha == pytest.approx(0.5 + 3 / 20)
    dial.report(255)  # 1 -> 255: two steps back
    assert dial.alpha == pytest.approx(0.5 + 1 / 20)


@settings(deadline=None)  # no timing in pass/fail: the machine may be busy
@given(st.lists(st.integers(0, 255), min_size=1, max_size=200), st.floats(0, 1))
def test_counter_and_delta_encoders_agree_on_small_turns(positions, start):
    counter = EncoderDial(50, modulus=256, alpha=start)
    delta = EncoderDial(50, alpha=start)
    counter.report(positions[0])
    previous = positions[0]
    for step in positions[1:]:
        small = (step % 21) - 10  # turns of at most 10 steps between two reports
        position = (previous + small) % 256
        counter.report(position)
        delta.report(small)
        previous = position
    assert 0.0 <= counter.alpha <= 1.0
    assert counter.alpha == pytest.approx(delta.alpha, abs=1e-9)


def test_set_puts_the_dial_where_a_trial_starts():
    dial = EncoderDial(10, alpha=0.9)
    dial.set(0.2)
    dial.report(1)
    assert dial.alpha == pytest.approx(0.3)
