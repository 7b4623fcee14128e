"""The latency test's stage statistics and its step probe (one step followed tick by tick)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.control.latency import (
    RESPONSE_FRACTION,
    STAGES,
    STAMPS,
    StepProbe,
    latency_figures,
    summary_ms,
)
from backend.control.sample import Sample
from backend.inputs.hub import InputHub
from backend.inputs.state import InputState

PERIOD = 0.002
REST = {"x": 0.0, "y": 0.0, "twist": 0.0, "grasp": False, "alpha": 0.0}

durations = st.lists(st.floats(min_value=0.0, max_value=10.0), min_size=1, max_size=60)


@settings(deadline=None)  # a shared machine: timing is no part of these
@given(durations)
def test_summary_is_ordered_in_ms_and_its_max_is_the_largest(values):
    out = summary_ms(values)
    assert out["p50"] is not None and out["p95"] is not None and out["max"] is not None
    assert out["p50"] <= out["p95"] <= out["max"]
    assert out["max"] == round(max(values) * 1e3, 2)
    assert min(values) * 1e3 - 0.01 <= out["p50"]


@settings(deadline=None)  # a shared machine: timing is no part of these
@given(durations, st.lists(st.sampled_from([math.nan, math.inf, -math.inf]), max_size=5))
def test_summary_ignores_what_was_not_seen(values, unseen):
    assert summary_ms(values + unseen) == summary_ms(values)


def test_summary_of_nothing_seen_is_none():
    assert summary_ms([]) == {"p50": None, "p95": None, "max": None}
    assert summary_ms([math.nan]) == {"p50": None, "p95": None, "max": None}


def one_step(t0: float, spans_s: list[float]) -> dict[str, float]:
    """Stamps starting at ``t0``, each stage lasting the next of ``spans_s``."""
    stamps = {"read": t0}
    for (_, start, end), span in zip(STAGES, spans_s, strict=True):
        stamps[end] = stamps[start] + span
    return stamps


def test_the_report_has_every_stage_and_end_to_end_is_their_sum_to_the_display():
    spans = [0.001, 0.004, 0.0005, 0.012, 0.020, 0.9]
    report = latency_figures("twin", "page", [one_step(100.0, spans)], loop_hz=500)
    assert report["robot"] == "twin" and report["input"] == "page" and report["steps"] == 1
    assert report["loop_hz"] == 500
    assert list(report["stages_ms"]) == [name for name, _, _ in STAGES]
    for (name, _, _), span in zip(STAGES, spans, strict=True):
        assert report["stages_ms"][name] == pytest.approx(
            dict.fromkeys(("p50", "p95", "max"), span * 1e3), abs=0.01
        )
    assert report["end_to_end_ms"]["max"] == pytest.approx(sum(spans[:5]) * 1e3, abs=0.01)
    assert report["drawn_ms"]["max"] == pytest.approx(sum(spans) * 1e3, abs=0.01)


@settings(deadline=None)  # a shared machine: timing is no part of these
@given(
    st.lists(
        st.lists(
            st.floats(min_value=0.0, max_value=1.0), min_size=len(STAGES), max_size=len(STAGES)
        ),
        min_size=1,
        max_size=20,
    )
)
def test_end_to_end_is_never_shorter_than_any_stage_before_the_display(all_spans):
    report = latency_figures("twin", "server", [one_step(5.0, s) for s in all_spans])
    assert report["steps"] == len(all_spans)
    e2e, drawn = report["end_to_end_ms"]["max"], report["drawn_ms"]["max"]
    assert e2e <= drawn + 0.01
    for name, _, end in STAGES:
        if end != "drawn":
            assert report["stages_ms"][name]["max"] <= e2e + 0.01


def test_a_step_missing_a_stamp_counts_only_where_it_was_seen():
    full = one_step(0.0, [0.001] * len(STAGES))
    no_page = {k: v for k, v in full.items() if k not in ("display", "drawn")}
    report = latency_figures("twin", "page", [no_page, {**full, "drawn": math.nan}])
    assert report["steps"] == 2
    assert report["drawn_ms"] == {"p50": None, "p95": None, "max": None}
    assert report["end_to_end_ms"]["max"] == pytest.approx(5.0, abs=0.01)  # the second step
    assert report["stages_ms"]["received_to_used"]["max"] == pytest.approx(1.0, abs=0.01)


def test_an_unknown_stamp_is_refused():
    with pytest.raises(ValueError, match="unknown stamps"):
        latency_figures("twin", "page", [{"read": 0.0, "recieved": 0.001}])
    assert set(STAMPS) == {s for _, a, b in STAGES for s in (a, b)}


# The probe, fed ticks as the control thread would.


def tick(
    k: int, *, y: float = 0.0, age: float = 0.0, v_sent=(0, 0, 0), v_meas=(0, 0, 0), stale=False
):
    z3 = np.zeros(3)
    return Sample(
        tick=k,
        t=k * PERIOD,
        alpha=0.0,
        joy_x=0.0,
        joy_y=y,
        joy_twist=0.0,
        grasp_button=False,
        input_age=math.inf if stale else age,
        a_user=z3,
        a_robot=z3,
        a_out=np.array(v_sent, dtype=float),
        v_sent=np.array(v_sent, dtype=float),
        v_measured=np.array(v_meas, dtype=float),
        theta_d=math.nan,
        p_tcp=np.array([0.5, 0.0, 0.3]),
        quat_tcp=np.array([1.0, 0.0, 0.0, 0.0]),
        q=np.zeros(7),
        dq=np.zeros(7),
        gripper_opening=0.085,
        grasp_phase="idle",
        stale_input=stale,
        speed_limited=False,
        workspace_limited=False,
        goal_limited=False,
    )


class Hub:
    """The real input hub on a clock the test sets; one page drives."""

    def __init__(self) -> None:
        self.now = 0.0
        self.hub = InputHub(lambda: self.now)
        self.hub.connect("page")

    def take(self, t_read: float, t_received: float) -> None:
        self.now = t_received
        self.hub.put("page", {**REST, "y": 0.8}, t_read=t_read)

    def latest_receipt(self) -> tuple[InputState | None, float]:
        return self.hub.latest_receipt()


def test_the_probe_stamps_use_sending_and_the_robot_s_response_in_order():
    hub, clock = Hub(), [0.0]
    probe = StepProbe(hub.latest_receipt, lambda: clock[0])
    probe.on_tick(tick(1, y=0.8, age=0.001, v_sent=(0.1, 0, 0)))  # not armed: not a step
    probe.arm()
    probe.on_tick(tick(2))  # at rest
    probe.on_tick(tick(3, y=0.8, stale=True, v_sent=(0, 0, 0)))  # stale: never used
    hub.take(t_read=4 * PERIOD - 0.003, t_received=4 * PERIOD - 0.001)
    clock[0] = 4 * PERIOD + 0.0002  # the command has gone when the listeners run
    probe.on_tick(tick(4, y=0.8, age=0.003, v_sent=(0.1, 0, 0)))
    assert probe.wait(0.0) is None  # used, the robot has not responded yet
    probe.arm()  # a timeout disarms; arm again and replay the step
    probe.on_tick(tick(4, y=0.8, age=0.003, v_sent=(0.1, 0, 0)))
    below = 0.1 * RESPONSE_FRACTION * 0.9
    probe.on_tick(tick(5, y=0.8, age=0.001, v_sent=(0.1, 0, 0), v_meas=(below, 0.5, 0)))  # sideways
    probe.on_tick(tick(6, y=0.8, age=0.001, v_sent=(0.1, 0, 0), v_meas=(0.03, 0, 0)))
    stamps = probe.wait(1.0)
    assert stamps is not None
    assert stamps.t_source_read == pytest.approx(4 * PERIOD - 0.003)
    assert stamps.t_hub_received == pytest.approx(4 * PERIOD - 0.001)
    assert stamps.t_used == pytest.approx(4 * PERIOD)
    assert stamps.t_sent == pytest.approx(4 * PERIOD + 0.0002)
    assert stamps.t_robot_responds == pytest.approx(6 * PERIOD)
    assert stamps.v_sent_base_m_s.tolist() == [0.1, 0.0, 0.0]
    # Done: later ticks change nothing until the next arm.
    probe.on_tick(tick(7, y=0.8, age=0.001, v_sent=(0.1, 0, 0), v_meas=(0.1, 0, 0)))
    assert probe.wait(0.0) == stamps


def test_a_receipt_of_a_newer_input_is_not_taken_for_the_step_s():
    hub = Hub()
    probe = StepProbe(hub.latest_receipt, lambda: 1.0)
    probe.arm()
    hub.take(t_read=0.5, t_received=0.6)  # a newer input than the one the tick used
    probe.on_tick(tick(4, y=0.8, age=0.002, v_sent=(0.0, 0.1, 0)))
    probe.on_tick(tick(5, y=0.8, age=0.002, v_sent=(0.0, 0.1, 0), v_meas=(0, 0.1, 0)))
    stamps = probe.wait(1.0)
    assert stamps is not None
    assert math.isnan(stamps.t_hub_received)
    assert stamps.t_source_read == pytest.approx(4 * PERIOD - 0.002)


def test_a_step_the_robot_never_answers_times_out_without_stamps():
    probe = StepProbe(Hub().latest_receipt, lambda: 0.0)
    probe.arm()
    probe.on_tick(tick(1, y=0.8, age=0.001, v_sent=(0.1, 0, 0)))
    probe.on_tick(tick(2, y=0.8, age=0.001, v_sent=(0.1, 0, 0), v_meas=(-0.1, 0, 0)))  # backwards
    assert probe.wait(0.01) is None


def test_the_hub_tells_when_it_took_its_newest_input():
    hub = Hub()
    assert hub.latest_receipt() == (None, pytest.approx(math.nan, nan_ok=True))
    hub.take(t_read=1.0, t_received=1.25)
    state, t_received = hub.latest_receipt()
    assert state is not None and state.t_read == 1.0 and t_received == 1.25
    hub.hub.release("page")  # the lease is gone: so is its input
    assert hub.latest_receipt()[0] is None
