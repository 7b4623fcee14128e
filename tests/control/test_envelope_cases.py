"""The safety envelope on the twin, judged by the limits bench's monitor (issue 14).

The six cases of the issue as regression tests, and property tests over random
input sequences: at every tick the TCP's measured speed stays within 5 % of
``v_max``, the TCP within 1 mm of the workspace box, a stale input stops the
command within the timeout plus one tick and the arm brakes to rest within as
long again, and no grasp leaves the box. ``EnvelopeMonitor`` (the bench's own
instrument) does the measuring; each test says what it saw when it fails.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from backend.control.loop import ControlLoop, LoopConfig, SimulatedClock
from backend.control.monitor import EnvelopeMonitor
from backend.control.sample import Sample
from backend.inputs.adversarial import NotAnInputState
from backend.inputs.state import InputState
from backend.robots.twin import TwinRobot
from backend.storage.recorder import MemoryRecorder
from sim.tasks import TASK_NAMES, WORKSPACE_MAX, goal_names, goal_position

PERIOD = 1.0 / 500.0
V_MAX = 0.1
V_BOUND = 1.05 * V_MAX
ALL_GOALS = [(task, goal) for task in TASK_NAMES for goal in goal_names(task)]

Axes = tuple[float, float, float]


class _Scripted:
    """An input source returning ``make(t)``: a test's own sequence of inputs."""

    def __init__(self, make: Callable[[float], Any]) -> None:
        self.make = make

    def read(self, now: float) -> Any:
        return self.make(now)


def stick(x: float = 0.0, y: float = 0.0, twist: float = 0.0, *, grasp: bool = False):
    """A fresh input at every tick: ``y`` drives base +x, ``x`` base -y, ``twist`` base +z."""
    return lambda t: InputState(x=x, y=y, twist=twist, grasp=grasp, alpha=0.0, t_read=t)


def drive(
    robot: TwinRobot,
    task: str,
    goal: str,
    phases: list[tuple[float, Callable[[float], Any]]],
    *,
    alpha_fixed: float | None = 0.0,
) -> tuple[list[Sample], EnvelopeMonitor]:
    """Run ``phases`` (duration s, input at loop time t) on a fresh scene; samples, monitor."""
    robot.reset(task, goal)
    config = LoopConfig(alpha_fixed=alpha_fixed)
    monitor = EnvelopeMonitor(config)
    bounds = [0.0]
    for seconds, _ in phases:
        bounds.append(bounds[-1] + seconds)

    def make(t: float) -> Any:
        for (_, phase), end in zip(phases, bounds[1:], strict=True):
            if t < end - 1e-9:
                return phase(t)
        return None

    loop = ControlLoop(
        robot,
        _Scripted(make),
        MemoryRecorder(),
        goal_position(task, goal),
        config=config,
        clock=SimulatedClock(),
        on_tick=monitor.observe,
    )
    loop.run(max_ticks=round(bounds[-1] / PERIOD))
    return loop.recorder.samples, monitor  # type: ignore[attr-defined]


def speeds(samples: list[Sample]) -> np.ndarray:
    """The TCP's measured speed over each tick (m/s), from its reported positions."""
    p = np.array([s.p_tcp for s in samples])
    t = np.array([s.t for s in samples])
    return np.linalg.norm(np.diff(p, axis=0), axis=1) / np.diff(t)


def no_violations(monitor: EnvelopeMonitor) -> str:
    figures = monitor.figures()
    return (
        f"violations {figures['violations_by_kind']}: max speed "
        f"{figures['max_tcp_speed_m_s']:.4f} m/s, max excursion "
        f"{figures['max_box_excursion_mm']:.2f} mm, first: {figures['examples'][:3]}"
    )


# -- the cases ------------------------------------------------------------------


def test_case_1_from_rest_the_tcp_speeds_up_to_v_max_without_overshoot(twin_robot):
    """Cylinder/far, alpha = 0, twist +1 from rest: today 0.119 m/s 27 ticks later."""
    samples, monitor = drive(twin_robot, "cylinder", "far", [(0.6, stick(twist=1.0))])
    v = speeds(samples)
    assert v.max() <= V_BOUND, f"{v.max():.4f} m/s at tick {int(v.argmax()) + 1}"
    assert v[100:].min() >= 0.09  # it does track the command: not a bound met by standing still
    assert monitor.violations["speed"] == 0, no_violations(monitor)


def test_case_1_reversals_and_dial_jumps_do_not_overshoot(twin_robot):
    """Direction flips every 0.2 s, then the dial jumping between the user and the robot."""
    flips = [(0.2, stick(y=1.0 if i % 2 == 0 else -1.0, twist=0.3)) for i in range(4)]

    def dial(alpha: float) -> Callable[[float], InputState]:
        return lambda t: InputState(x=1.0, y=0.0, twist=-1.0, grasp=False, alpha=alpha, t_read=t)

    jumps = [(0.1, dial(float(i % 2))) for i in range(6)]
    _, monitor = drive(twin_robot, "cylinder", "far", flips + jumps, alpha_fixed=None)
    assert monitor.violations["speed"] == 0, no_violations(monitor)


def test_case_2_and_3_the_floor_corner_neither_winds_up_nor_lets_the_tcp_out(twin_robot):
    """Into the (+x, -y) floor corner, -z against the table, then straight back out.

    Today the wrist touches the table, -z slides the TCP 61 mm out through the +x
    face, and the wound-up joint targets release in a stick-slip at 0.23 m/s.
    """
    phases = [
        (7.0, stick(x=1.0, y=1.0, twist=-1.0)),  # base (+x, -y, -z): into the corner
        (1.5, stick(twist=-1.0)),  # pure -z against the floor
        (1.0, stick(x=-1.0, y=-1.0, twist=1.0)),  # release: back out
    ]
    _, monitor = drive(twin_robot, "cylinder", "far", phases)
    assert monitor.ticks == 4750
    assert monitor.violations["box"] == 0, no_violations(monitor)
    assert monitor.violations["speed"] == 0, no_violations(monitor)


def test_case_3_pushing_along_the_x_face_keeps_the_tcp_inside(twin_robot):
    """Up to the +x face, then +y along it: today 3 mm outside while the stick is held."""
    phases = [(3.0, stick(y=1.0)), (2.0, stick(x=-1.0)), (1.0, stick(x=1.0, y=1.0))]
    samples, monitor = drive(twin_robot, "cylinder", "far", phases)
    assert max(s.p_tcp[0] for s in samples) >= WORKSPACE_MAX[0] - 0.005  # it got to the face
    assert monitor.violations["box"] == 0, no_violations(monitor)


def test_case_4_a_grasp_at_the_x_face_stays_in_the_box(twin_robot):
    """Grasp pressed at the +x face: today the approach takes the TCP to x = 0.93 (face 0.88)."""
    phases = [(3.0, stick(y=1.0)), (0.1, stick(grasp=True)), (4.5, stick())]
    samples, monitor = drive(twin_robot, "cylinder", "far", phases)
    assert max(s.p_tcp[0] for s in samples) <= WORKSPACE_MAX[0] + 0.001
    assert monitor.violations["grasp_box"] == 0, no_violations(monitor)


def test_case_4_a_grasp_at_the_top_face_stays_in_the_box(twin_robot):
    """Grasp pressed at the top face: today the lift takes the TCP to z = 0.55 (face 0.50)."""
    phases = [(1.5, stick(twist=1.0)), (0.1, stick(grasp=True)), (4.5, stick())]
    samples, monitor = drive(twin_robot, "cylinder", "far", phases)
    assert max(s.p_tcp[2] for s in samples) <= WORKSPACE_MAX[2] + 0.001
    assert monitor.violations["grasp_box"] == 0, no_violations(monitor)


def test_case_5_the_record_shows_the_grasps_motion(twin_robot):
    """During a grasp ``v_sent`` is what the arm was told (today 0) and the arm follows it."""
    phases = [(0.05, stick(grasp=True)), (4.0, stick())]
    samples, _ = drive(twin_robot, "cylinder", "far", phases)
    v = speeds(samples)
    grasping = [
        (s, v_k)
        for s, v_k in zip(samples[1:], v, strict=True)
        if s.grasp_phase in ("approach", "lift") and v_k > 0.02
    ]
    assert len(grasping) > 50, "the grasp should have moved the arm"
    for s, v_k in grasping:
        told = float(np.linalg.norm(s.v_sent))
        assert told > 0.0, f"v_sent is zero at t={s.t:.3f} s while the arm moves at {v_k:.3f}"
        assert told <= 1.05 * V_MAX


def test_case_6_an_object_with_a_nan_axis_does_not_move_the_arm(twin_robot):
    """Another type with x = NaN: today full speed, because the deadzone mapped NaN to +-1."""
    phases = [(0.4, lambda t: NotAnInputState(math.nan, math.nan, math.nan, False, 0.0, t))]
    samples, monitor = drive(twin_robot, "cylinder", "far", phases)
    assert speeds(samples).max() < 0.002
    assert all(s.stale_input and not s.a_out.any() for s in samples)
    assert monitor.figures()["violations"] == 0


# -- property tests over random input sequences -----------------------------------------

full = st.sampled_from([-1.0, 0.0, 1.0])
axis = st.one_of(full, full, st.floats(-1.0, 1.0))
dial = st.one_of(st.sampled_from([0.0, 1.0]), st.floats(0.0, 1.0))
#: How a segment's input arrives: fresh every tick, stamped once at its start (goes stale
#: after the timeout), nothing at all, stamped in the future, or an invalid object.
MODES = ("fresh", "fresh", "fresh", "held", "none", "future", "invalid")
segment = st.tuples(
    st.sampled_from(MODES),
    st.tuples(axis, axis, axis),
    dial,
    st.booleans(),
    st.integers(1, 200),
)


def sequence_source(
    segments: list[tuple[str, Axes, float, bool, int]], start_ticks: int, first: Axes
) -> tuple[Callable[[float], Any], int]:
    """The input at loop time t for a run of ``start_ticks`` ticks of ``first``, then ``segments``.

    Returns the function and the run's total ticks.
    """
    edges = [start_ticks]
    for *_, n in segments:
        edges.append(edges[-1] + n)

    def make(t: float) -> Any:
        k = round(t / PERIOD)
        if k < start_ticks:
            return InputState(*first, grasp=False, alpha=0.0, t_read=t)
        for i, (mode, (x, y, tw), alpha, grasp, _) in enumerate(segments):
            if k >= edges[i + 1]:
                continue
            if mode == "none":
                return None
            if mode == "invalid":
                return NotAnInputState(math.nan, y, tw, True, alpha, t)
            t_read = {"fresh": t, "held": edges[i] * PERIOD, "future": t + 0.5}[mode]
            return InputState(x, y, tw, grasp, alpha, t_read)
        return None

    return make, edges[-1]


@settings(
    max_examples=12,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    # An example is a second or two of simulation: shrinking one took minutes. The failure
    # message says which bound broke, when and in which segment.
    phases=[Phase.explicit, Phase.reuse, Phase.generate],
)
@given(
    where=st.sampled_from(ALL_GOALS),
    first=st.tuples(full, full, full),
    start_ticks=st.integers(0, 1800),
    segments=st.lists(segment, min_size=1, max_size=8),
    dial_free=st.booleans(),
)
def test_property_every_tick_stays_in_the_envelope(
    twin_robot, where, first, start_ticks, segments, dial_free
):
    """Full deflection for up to 3.6 s (into a wall, an edge or a corner), then anything."""
    task, goal = where
    make, ticks = sequence_source(segments, start_ticks, first)
    _, monitor = drive(
        twin_robot, task, goal, [(ticks * PERIOD, make)], alpha_fixed=None if dial_free else 0.0
    )
    assert monitor.ticks == ticks
    figures = monitor.figures()
    assert figures["violations"] == 0, no_violations(monitor)
