"""The input hub's dial: a reset puts a relative dial at the trial's start; a knob stays."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from backend.inputs.hub import InputHub
from backend.inputs.state import InvalidInputError

alphas = st.floats(0.0, 1.0, allow_nan=False)


def message(alpha: float, **dial: object) -> dict[str, object]:
    return {"x": 0.0, "y": 0.0, "twist": 0.0, "grasp": False, "alpha": alpha, **dial}


def driven_hub() -> InputHub:
    hub = InputHub(lambda: 0.0)
    assert hub.connect("page")
    return hub


@given(start=alphas, left_at=alphas, turned_to=alphas)
def test_a_relative_dial_is_at_the_reset_until_the_page_turns_it_from_there(
    start: float, left_at: float, turned_to: float
):
    hub = driven_hub()
    epoch = hub.dial_status().epoch
    hub.put("page", message(left_at, dial="relative", dial_epoch=epoch))
    new = hub.reset_dial(start)
    assert new == epoch + 1
    latest = hub.read(0.0)
    assert latest is not None and latest.alpha == start  # at once, before the page knows
    # The page has not seen the reset: whatever it still reads, the dial is at the start.
    hub.put("page", message(left_at, dial="relative", dial_epoch=epoch))
    latest = hub.read(0.0)
    assert latest is not None and latest.alpha == start
    assert hub.dial_status().reading == left_at
    # It applied the reset and turned the dial: from now on its alpha is the dial's.
    hub.put("page", message(turned_to, dial="relative", dial_epoch=new))
    latest = hub.read(0.0)
    assert latest is not None and latest.alpha == turned_to


@given(start=alphas, knob=alphas)
def test_an_absolute_knob_is_alpha_whatever_the_reset(start: float, knob: float):
    hub = driven_hub()
    hub.put("page", message(knob, dial="absolute", dial_epoch=0))
    hub.reset_dial(start)
    for _ in range(2):
        latest = hub.read(0.0)
        assert latest is not None and latest.alpha == knob
        hub.put("page", message(knob, dial="absolute", dial_epoch=0))
    status = hub.dial_status()
    assert (status.absolute, status.reading, status.alpha) == (True, knob, start)


@pytest.mark.parametrize(
    ("extra", "field"),
    [
        ({"dial": "sideways"}, "dial"),
        ({"dial": 1}, "dial"),
        ({"dial_epoch": -1}, "dial_epoch"),
        ({"dial_epoch": 1.5}, "dial_epoch"),
        ({"dial_epoch": True}, "dial_epoch"),
        ({"dial_epoch": "3"}, "dial_epoch"),
    ],
)
def test_a_bad_dial_field_is_refused_and_changes_nothing(extra: dict[str, object], field: str):
    hub = driven_hub()
    hub.put("page", message(0.3, dial="relative", dial_epoch=0))
    before = (hub.read(0.0), hub.dial_status())
    with pytest.raises(InvalidInputError, match=field):
        hub.put("page", message(0.9, **extra))
    assert (hub.read(0.0), hub.dial_status()) == before


def test_a_reset_outside_zero_to_one_is_refused():
    hub = driven_hub()
    with pytest.raises(InvalidInputError, match="alpha"):
        hub.reset_dial(1.5)
    assert hub.dial_status().epoch == 0


def test_a_new_driver_s_dial_is_unknown_until_its_first_input():
    hub = driven_hub()
    hub.put("page", message(0.8, dial="absolute"))
    assert hub.dial_status().absolute is True
    hub.claim("experimenter", force=True)
    status = hub.dial_status()
    assert (status.absolute, status.reading) == (None, None)
