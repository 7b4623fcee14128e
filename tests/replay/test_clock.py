"""The replay clock on a hand-driven wall clock: play, pause, seek, speed, the end."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from backend.replay.clock import MAX_SPEED, MIN_SPEED, ReplayClock


class Wall:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


durations = st.floats(min_value=0.0, max_value=1e4, allow_nan=False)
times = st.floats(allow_nan=False, allow_infinity=True)
speeds = st.floats(min_value=MIN_SPEED, max_value=MAX_SPEED)
steps = st.lists(st.floats(min_value=0.0, max_value=100.0), max_size=20)


@given(duration=durations, t=times)
def test_seek_sets_the_time_clamped_to_the_time_line(duration, t):
    clock = ReplayClock(duration, wall=Wall())
    got = clock.seek(t)
    assert got == min(max(t, 0.0), duration)
    assert clock.t == got
    assert not clock.playing


@given(duration=durations, speed=speeds, dts=steps)
def test_playing_advances_by_speed_times_wall_time_and_stops_at_the_end(duration, speed, dts):
    wall = Wall()
    clock = ReplayClock(duration, wall=wall)
    clock.set_speed(speed)
    clock.play()
    elapsed = 0.0
    previous = clock.t
    for dt in dts:
        wall.now += dt
        elapsed += dt
        t = clock.t
        assert previous <= t <= duration  # never backwards, never past the end
        expected = min(elapsed * speed, duration)
        assert t == pytest.approx(expected, rel=1e-9, abs=1e-9)
        if elapsed * speed >= duration:
            assert not clock.playing and t == duration
        previous = t


@given(duration=st.floats(min_value=1.0, max_value=1e3), hold=st.floats(0.0, 50.0))
def test_pause_holds_the_time_and_play_goes_on_from_there(duration, hold):
    wall = Wall()
    clock = ReplayClock(duration, wall=wall)
    clock.play()
    wall.now += 0.5
    clock.pause()
    assert clock.t == pytest.approx(0.5)
    wall.now += hold
    assert clock.t == pytest.approx(0.5)
    clock.play()
    wall.now += 0.25
    assert clock.t == pytest.approx(0.75)


def test_seek_while_playing_keeps_playing_from_the_new_time():
    wall = Wall()
    clock = ReplayClock(10.0, wall=wall)
    clock.play()
    wall.now += 1.0
    clock.seek(6.0)
    assert clock.playing
    wall.now += 1.0
    assert clock.t == pytest.approx(7.0)


def test_speed_changes_apply_from_now_on_and_play_at_the_end_starts_again():
    wall = Wall()
    clock = ReplayClock(10.0, wall=wall)
    clock.play()
    wall.now += 2.0
    clock.set_speed(4.0)
    wall.now += 1.0
    assert clock.t == pytest.approx(6.0)
    wall.now += 5.0
    assert clock.t == 10.0 and not clock.playing
    assert clock.toggle() is True  # at the end: from the start again
    assert clock.t == 0.0


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf, MAX_SPEED * 2])
def test_a_bad_speed_is_refused_and_changes_nothing(bad):
    clock = ReplayClock(10.0, wall=Wall())
    with pytest.raises(ValueError, match="speed"):
        clock.set_speed(bad)
    assert clock.speed == 1.0


@pytest.mark.parametrize("bad", [-1.0, math.nan, math.inf])
def test_a_bad_duration_or_seek_is_refused(bad):
    with pytest.raises(ValueError, match="duration_s"):
        ReplayClock(bad)
    clock = ReplayClock(5.0, wall=Wall())
    with pytest.raises(ValueError, match="NaN"):
        clock.seek(math.nan)
    assert clock.t == 0.0
