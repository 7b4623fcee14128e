"""The fixed-rate shared-autonomy loop and its clocks.

Each tick: sample the newest input, read the robot, compute the robot's
command and the arbitrated output (paper, "System implementation"), apply the
goal rule and the safety limits, command the robot, compute the disagreement
angle (paper, "Metrics"), and hand one ``Sample`` to the recorder. Nothing in a
tick waits on the network or on storage.

Two clocks drive it: ``RealTimeClock`` sleeps to each deadline (then spins the
last fraction of a millisecond, for sub-millisecond jitter), ``SimulatedClock``
jumps to it, so tests and simulations run as fast as the computer allows with
the very same tick.
"""

from __future__ import annotations

import gc
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, MutableSequence
from dataclasses import dataclass, field, fields, replace
from functools import cached_property
from typing import Protocol

import numpy as np
import numpy.typing as npt

from backend.control.arbitration import (
    ZERO_VEC,
    Vec3,
    agency_cap_alpha3,
    arbitrate3,
    check_theta_max,
    disagreement_angle3,
    goal_rule3,
    robot_command3,
)
from backend.control.goal_inference import (
    GoalInferenceConfig,
    check_goals,
    inferred_goal,
    uniform_posterior,
    update_posterior,
)
from backend.control.limits import (
    GRASP_EDGE_MESSAGE,
    WORKSPACE_BRAKE_S,
    Workspace,
    brake_to_workspace3,
    clamp_speed3,
    grasp_path_inside3,
    is_stale,
)
from backend.control.sample import Sample
from backend.inputs.joystick import DEFAULT_DEADZONE, joystick_to_velocity3
from backend.inputs.state import InputSource, InputState, input_problem
from backend.robots.base import Robot
from backend.stats import percentiles
from backend.storage.recorder import Recorder
from sim.grasp_phase import GraspPhase
from sim.tasks import APPROACH_DISTANCE_M, LIFT_HEIGHT_M, WORKSPACE_MAX, WORKSPACE_MIN

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False
# The arbitration's own zero: a zero command is then the same object all the way through,
# and its sample shares the read-only zero array instead of making one each tick.
_ZERO_VEC: Vec3 = ZERO_VEC
#: The order in which the tick passes ``Sample``'s fields (positionally, for speed).
_SAMPLE_FIELDS: tuple[str, ...] = (
    "tick",
    "t",
    "alpha",
    "joy_x",
    "joy_y",
    "joy_twist",
    "grasp_button",
    "input_age",
    "a_user",
    "a_robot",
    "a_out",
    "v_sent",
    "v_measured",
    "theta_d",
    "p_tcp",
    "quat_tcp",
    "q",
    "dq",
    "gripper_opening",
    "grasp_phase",
    "stale_input",
    "speed_limited",
    "workspace_limited",
    "goal_limited",
    "estop",
    "before_start",
    "alpha_used",
    "alpha_capped",
    "goal_posterior",
    "goal_inferred",
    "p_object",
    "quat_object",
)
if tuple(f.name for f in fields(Sample)) != _SAMPLE_FIELDS:
    raise ImportError(
        "backend.control.sample.Sample's fields are not those the control tick passes "
        f"in order: {_SAMPLE_FIELDS}; update ControlLoop.tick and _SAMPLE_FIELDS"
    )
#: Each grasp phase's plain string (an enum's ``.value`` is a descriptor call, at 500 Hz).
_PHASE_VALUE: dict[GraspPhase, str] = {phase: phase.value for phase in GraspPhase}


class Clock(Protocol):
    """Loop time in seconds, and a way to wait for a deadline on it."""

    def now(self) -> float:
        """Current time (s)."""
        ...

    def sleep_until(self, deadline: float) -> None:
        """Return at ``deadline`` (s) or as soon after it as possible."""
        ...


class RealTimeClock:
    """Wall time from a monotonic counter; sleeps, then spins the last ``spin_s`` seconds.

    ``time.sleep`` alone wakes up to a millisecond late; spinning the last
    0.3 ms costs that much CPU per tick and brings lateness to microseconds.
    ``speed`` > 1 runs time faster than the wall clock by that factor (a
    rehearsal with the scripted participant); ``spin_s`` stays wall seconds.
    """

    def __init__(self, *, spin_s: float = 0.0003, speed: float = 1.0) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"clock speed must be > 0, got {speed}")
        self.spin_s = spin_s
        self.speed = speed
        self._t0 = time.perf_counter()

    def now(self) -> float:
        """Seconds since the clock was made (times ``speed``)."""
        return (time.perf_counter() - self._t0) * self.speed

    def describe_lateness(self, late_s: float) -> str:
        """``late_s`` of this clock's time, said in its terms (a rehearsal's is sped up)."""
        if self.speed == 1.0:
            return f"{late_s * 1e3:.2f} ms late"
        return (
            f"simulated clock behind by {late_s:.3f} s "
            f"({late_s / self.speed * 1e3:.2f} ms of wall time at rehearsal speed {self.speed:g})"
        )

    def sleep_until(self, deadline: float) -> None:
        """Sleep until ``spin_s`` (wall) before ``deadline``, then spin to it."""
        remaining = (deadline - self.now()) / self.speed - self.spin_s
        if remaining > 0:
            time.sleep(remaining)
        while self.now() < deadline:
            pass


def _describe_lateness(clock: Clock, late_s: float) -> str:
    """How late the loop is, in ``clock``'s own terms when it has them."""
    describe = getattr(clock, "describe_lateness", None)
    return str(describe(late_s)) if describe is not None else f"{late_s * 1e3:.2f} ms late"


class SimulatedClock:
    """Time that jumps to each deadline: the loop runs as fast as it can compute."""

    def __init__(self, start: float = 0.0) -> None:
        self._now = start

    def now(self) -> float:
        """The last deadline reached (s)."""
        return self._now

    def sleep_until(self, deadline: float) -> None:
        """Jump to ``deadline`` (never backwards)."""
        self._now = max(self._now, deadline)


@dataclass(frozen=True)
class LoopConfig:
    """What the loop needs to know; the defaults are the paper's values.

    Speeds in m/s, distances in m, times in s. ``alpha_fixed`` set means alpha
    is fixed (perception test); None means the participant's dial sets it,
    starting at ``alpha_initial`` until the first input arrives.
    ``workspace_brake_s`` is the braking time constant of the box rule (s; see
    ``backend.control.limits``): the velocity toward a face is at most the measured
    distance to it divided by this.
    """

    rate_hz: float = 500.0
    v_max: float = 0.1
    slow_radius: float = 0.05
    goal_tol: float = 0.005
    input_timeout_s: float = 0.1
    deadzone: float = DEFAULT_DEADZONE
    alpha_fixed: float | None = None
    alpha_initial: float = 0.5
    #: The TCP safety box (m, base frame): the study scene's, around the table's task area.
    workspace: Workspace = field(
        default_factory=lambda: Workspace(
            lo=tuple(float(c) for c in WORKSPACE_MIN),  # type: ignore[arg-type]
            hi=tuple(float(c) for c in WORKSPACE_MAX),  # type: ignore[arg-type]
        )
    )
    #: Braking time constant of the box rule (s).
    workspace_brake_s: float = WORKSPACE_BRAKE_S
    #: The grasp action's path, checked against the box before a grasp starts (m).
    grasp_approach_m: float = APPROACH_DISTANCE_M
    grasp_lift_m: float = LIFT_HEIGHT_M

    def __post_init__(self) -> None:
        checks = {
            "workspace_brake_s": self.workspace_brake_s > 0,
            "rate_hz": self.rate_hz > 0,
            "v_max": self.v_max > 0,
            "slow_radius": self.slow_radius > 0,
            "goal_tol": self.goal_tol >= 0,
            "input_timeout_s": self.input_timeout_s > 0,
            "deadzone": 0 <= self.deadzone < 1,
            "alpha_initial": 0 <= self.alpha_initial <= 1,
            "alpha_fixed": self.alpha_fixed is None or 0 <= self.alpha_fixed <= 1,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            values = ", ".join(f"{n}={getattr(self, n)!r}" for n in bad)
            raise ValueError(f"invalid loop settings: {values}")

    @cached_property
    def period_s(self) -> float:
        """The control period (s)."""
        return 1.0 / self.rate_hz


@dataclass(slots=True)
class TickTiming:
    """Where the last tick's time went (ns): reads, decisions, command, recording."""

    read_ns: int = 0
    decide_ns: int = 0
    command_ns: int = 0
    record_ns: int = 0

    @property
    def total_ns(self) -> int:
        """The whole tick (ns)."""
        return self.read_ns + self.decide_ns + self.command_ns + self.record_ns


@dataclass
class RunStats:
    """What ``ControlLoop.run`` measured: one entry per tick, times in s.

    ``RunStats()`` keeps every tick (benchmarks, tests); ``RunStats.bounded(n)``
    keeps the newest ``n`` (a service that runs for hours).
    """

    ticks: int = 0
    missed_ticks: int = 0
    #: Of ``missed_ticks``, those lost while the loop's thread was not running: it was on
    #: a CPU for less than half of the time since its previous tick started, so the OS or
    #: the hypervisor held it off, another thread held the GIL, or the thread itself
    #: blocked (on a lock, say). The rest were lost to the loop's own work (a long tick,
    #: a garbage collection).
    missed_ticks_waiting: int = 0
    #: Start time of each tick on the loop clock (s).
    tick_starts: MutableSequence[float] = field(default_factory=list)
    #: How late each tick started after its deadline (s).
    lateness: MutableSequence[float] = field(default_factory=list)
    #: Compute time of each tick (ns).
    compute_ns: MutableSequence[int] = field(default_factory=list)

    def timing_figures(self, period_s: float) -> dict[str, dict[str, float | None]]:
        """p50, p99 and max of period jitter (ms), lateness (ms) and tick compute (us).

        Period jitter is each tick's start-to-start interval minus ``period_s``, in
        absolute value. Safe to call from another thread while the loop runs (the
        series are copied first).
        """
        starts = np.array(list(self.tick_starts))
        jitter_ms = np.abs(np.diff(starts) - period_s) * 1e3 if starts.size > 1 else np.zeros(0)
        return {
            "period_jitter_ms": percentiles(jitter_ms, 50, 99, with_max=True),
            "lateness_ms": percentiles(np.array(list(self.lateness)) * 1e3, 50, 99, with_max=True),
            "tick_compute_us": percentiles(
                np.array(list(self.compute_ns)) / 1e3, 50, 99, with_max=True
            ),
        }

    @property
    def missed_ticks_busy(self) -> int:
        """Missed ticks the loop's own thread was busy for (see ``missed_ticks_waiting``)."""
        return self.missed_ticks - self.missed_ticks_waiting

    @classmethod
    def bounded(cls, n: int) -> RunStats:
        """Stats that remember only the newest ``n`` ticks (counters stay totals)."""
        return cls(
            tick_starts=deque(maxlen=n), lateness=deque(maxlen=n), compute_ns=deque(maxlen=n)
        )


class ControlLoop:
    """The shared-autonomy control loop over one robot, one input source and one recorder.

    ``p_goal`` is the trial's pre-grasp goal (m, base frame). ``on_tick`` is
    called with every sample after it is recorded (the scripted participant
    perceives the arm through it). ``latest`` holds the newest sample for
    readers on other threads (the 3D view); it is replaced, never mutated.

    Whatever the source returns that is not a valid ``InputState`` (or None) is
    refused: the tick treats it as no input (zero command, recorded as stale
    input) and ``on_input_refused(t, reason)`` is called, with a warning logged,
    once at the start of each run of consecutive refused reads, not per tick.
    """

    def __init__(
        self,
        robot: Robot,
        inputs: InputSource,
        recorder: Recorder,
        p_goal: npt.ArrayLike,
        *,
        config: LoopConfig | None = None,
        clock: Clock | None = None,
        on_tick: Callable[[Sample], None] | None = None,
        on_input_refused: Callable[[float, str], None] | None = None,
    ) -> None:
        self.robot = robot
        self.inputs = inputs
        self.recorder = recorder
        self.config = config or LoopConfig()
        self.clock: Clock = clock or SimulatedClock()
        self.on_tick = on_tick
        self.on_input_refused = on_input_refused
        self.p_goal = np.array(p_goal, dtype=float).reshape(3)
        self.latest: Sample | None = None
        self.timing = TickTiming()
        self._tick = 0
        self._alpha = (
            self.config.alpha_fixed
            if self.config.alpha_fixed is not None
            else self.config.alpha_initial
        )
        self._grasp_was_down = False
        # a_user of the newest input: the stick changes at the input's rate (a browser
        # page sends at its frame rate), not at every tick.
        self._a_user: Vec3 = _ZERO_VEC
        self._a_user_arr: FloatArray = _ZERO3
        self._a_user_input: InputState | None = None
        self._a_user_config: LoopConfig | None = None
        # The newest input object found valid: a source's input is checked once, when new.
        self._checked_input: InputState | None = None
        self._refusing = False
        #: Ticks whose input was refused (not a valid InputState), since construction.
        self.refused_ticks = 0
        #: Runs of consecutive refused reads (each one warned about once).
        self.refused_episodes = 0
        self._stop = threading.Event()
        #: While True (the emergency stop), every tick commands zero and no grasp starts.
        self.halted = False
        #: While True (a trial armed, not started), the arm holds still and no grasp starts,
        #: but the dial sets alpha; samples are marked ``before_start``.
        self.before_start = False
        #: Grasp presses refused because the grasp's path would leave the box (a count),
        #: and the last one: (loop time s, the reason the panel shows).
        self.grasp_refusals = 0
        self.last_grasp_refusal: tuple[float, str] | None = None
        #: The agency cap's theta_max (rad), or None: alpha is used as requested.
        self.theta_max_rad: float | None = None
        # Goal inference: the candidates (None: off, the robot heads for p_goal), the
        # filter's settings and its belief.
        self._goal_candidates3: tuple[Vec3, ...] | None = None
        self._inference = GoalInferenceConfig()
        self._goal_posterior: tuple[float, ...] = ()

    @property
    def p_goal(self) -> FloatArray:
        """The trial's pre-grasp goal (m, base frame, shape (3,)); set it between ticks."""
        return self._p_goal

    @p_goal.setter
    def p_goal(self, value: npt.ArrayLike) -> None:
        goal = np.array(value, dtype=float).reshape(3)
        if not np.all(np.isfinite(goal)):
            raise ValueError(f"p_goal must be finite, got {goal}")
        goal.flags.writeable = False
        self._p_goal = goal
        self._p_goal3: Vec3 = (float(goal[0]), float(goal[1]), float(goal[2]))

    @property
    def alpha(self) -> float:
        """The alpha the next tick starts from (fixed, or the dial's newest valid value)."""
        return self._alpha

    def set_alpha_mode(self, alpha_fixed: float | None, alpha_initial: float = 0.5) -> None:
        """Fix alpha (``alpha_fixed``), or hand it to the dial starting at ``alpha_initial``.

        Takes effect at the next tick; call it from the loop's own thread (a
        ``before_tick`` hook) or while the loop is not running.
        """
        self.config = replace(self.config, alpha_fixed=alpha_fixed, alpha_initial=alpha_initial)
        self._alpha = alpha_fixed if alpha_fixed is not None else alpha_initial

    def set_agency_cap(self, theta_max_rad: float | None) -> None:
        """Cap alpha so Eq. 1 stays within ``theta_max_rad`` of the user (None: no cap).

        Call it between ticks (a ``before_tick`` hook, or while the loop is stopped).
        """
        self.theta_max_rad = None if theta_max_rad is None else check_theta_max(theta_max_rad)

    def set_goal_inference(
        self,
        candidates: npt.ArrayLike | None,
        config: GoalInferenceConfig | None = None,
    ) -> None:
        """Infer the goal among ``candidates`` (m, base frame, 2-3 rows); None: use ``p_goal``.

        Resets the belief to uniform. Call it between ticks.
        """
        if candidates is None:
            self._goal_candidates3 = None
            self._goal_posterior = ()
            return
        goals = check_goals([tuple(row) for row in np.asarray(candidates, dtype=float)])
        self._goal_candidates3 = goals
        self._inference = config or GoalInferenceConfig()
        self._goal_posterior = uniform_posterior(len(goals))

    @property
    def goal_candidates(self) -> tuple[Vec3, ...] | None:
        """Goal inference's candidate goals (m, base frame), or None when it is off."""
        return self._goal_candidates3

    @property
    def goal_posterior(self) -> tuple[float, ...]:
        """Goal inference's current belief over the candidates (empty when it is off)."""
        return self._goal_posterior

    def restart_ticks(self) -> None:
        """Number the next tick 0 (a trial's samples count from its first tick)."""
        self._tick = 0

    def request_stop(self) -> None:
        """Ask ``run`` to return after the current tick (thread-safe)."""
        self._stop.set()

    def tick(self, t: float) -> Sample:
        """Run one control tick at loop time ``t`` (s) and return its sample."""
        cfg = self.config
        t0 = time.perf_counter_ns()
        inp = self.inputs.read(t)
        state = self.robot.read_state()
        t1 = time.perf_counter_ns()

        refusal: str | None = None
        if inp is not None and inp is not self._checked_input:
            # A new object from the source (a few per second from a person): check it once.
            refusal = input_problem(inp)
            if refusal is None:
                self._checked_input = inp
            else:
                inp = None  # refused: as if there were no input at all
                self.refused_ticks += 1
        report_refusal = refusal is not None and not self._refusing
        self._refusing = refusal is not None
        if report_refusal:
            self.refused_episodes += 1
            log.warning(
                "input refused at t=%.3f s (%s): treated as no input, the arm stops", t, refusal
            )

        input_age = math.inf if inp is None else t - inp.t_read
        stale = is_stale(input_age, cfg.input_timeout_s)
        if inp is not None and not stale and cfg.alpha_fixed is None:
            self._alpha = inp.alpha
        alpha = self._alpha
        px, py, pz = state.p_tcp.tolist()
        p_tcp: Vec3 = (px, py, pz)
        # A robot reporting a non-finite position gets no motion command at all.
        invalid_state = not (math.isfinite(px) and math.isfinite(py) and math.isfinite(pz))
        if invalid_state:
            p_tcp = _ZERO_VEC
        p_goal = self._p_goal3
        if inp is None:
            a_user, a_user_arr = _ZERO_VEC, _ZERO3
        elif inp is self._a_user_input and cfg is self._a_user_config:
            # The same input as the last tick's (inputs are immutable): the same command.
            a_user, a_user_arr = self._a_user, self._a_user_arr
        else:
            a_user = joystick_to_velocity3(inp, cfg.v_max, cfg.deadzone)
            a_user_arr = np.array(a_user)
            a_user_arr.flags.writeable = False  # shared by the samples of this input
            self._a_user, self._a_user_input, self._a_user_config = a_user, inp, cfg
            self._a_user_arr = a_user_arr
        grasping = state.grasp_phase.running
        halted = self.halted
        holding = self.before_start
        driving = not (stale or grasping or halted or invalid_state or holding)
        goals = self._goal_candidates3
        goal_index: int | None = None
        assisted = True
        if goals is not None:
            if driving:  # evidence only from commands that move the arm
                self._goal_posterior = update_posterior(
                    self._goal_posterior, p_tcp, a_user, goals, cfg.period_s, self._inference
                )
            goal_index = inferred_goal(self._goal_posterior, self._inference.threshold)
            assisted = goal_index is not None
            if goal_index is not None:
                p_goal = goals[goal_index]
        a_robot = (
            robot_command3(p_tcp, p_goal, cfg.v_max, cfg.slow_radius, cfg.goal_tol)
            if assisted
            else _ZERO_VEC
        )
        alpha_used, alpha_capped = alpha, False
        if not driving:
            a_out = _ZERO_VEC
            goal_limited = speed_limited = workspace_limited = False
        else:
            if self.theta_max_rad is not None:
                alpha_used, alpha_capped = agency_cap_alpha3(
                    a_user, a_robot, alpha, self.theta_max_rad
                )
            a_out = arbitrate3(a_user, a_robot, alpha_used)
            if assisted:  # no goal to slow down at while none is inferred
                a_out, goal_limited = goal_rule3(
                    a_out, a_user, a_robot, p_tcp, p_goal, cfg.goal_tol
                )
            else:
                goal_limited = False
            a_out, speed_limited = clamp_speed3(a_out, cfg.v_max)
            a_out, workspace_limited = brake_to_workspace3(
                a_out, p_tcp, cfg.workspace, cfg.workspace_brake_s
            )
        grasp_down = inp is not None and not stale and not halted and inp.grasp
        # A button held down across the start does not start a grasp: only a new press.
        press = grasp_down and not self._grasp_was_down and not holding
        self._grasp_was_down = grasp_down
        a_out_arr = _ZERO3 if a_out is _ZERO_VEC else np.array(a_out)
        t2 = time.perf_counter_ns()

        if press and not grasping and not invalid_state:
            if not self._grasp_path_inside(p_tcp, state.quat_tcp):
                self.grasp_refusals += 1
                self.last_grasp_refusal = (t, GRASP_EDGE_MESSAGE)
                log.warning(
                    "grasp refused at t=%.3f s, TCP at %s: %s", t, p_tcp, GRASP_EDGE_MESSAGE
                )
            elif self.robot.start_grasp():
                log.info("grasp started at t=%.3f s, TCP at %s", t, p_tcp)
        if halted:
            self.robot.stop()
            v_sent = _ZERO3
        else:
            v_sent = self.robot.command_velocity(a_out_arr, cfg.period_s)
        t3 = time.perf_counter_ns()

        # Positional: a keyword call of the 32 fields costs three times as much (checked
        # against Sample's field order at import, see _SAMPLE_FIELDS).
        sample = Sample(
            self._tick,  # tick
            t,  # t
            alpha,  # alpha
            0.0 if inp is None else inp.x,  # joy_x
            0.0 if inp is None else inp.y,  # joy_y
            0.0 if inp is None else inp.twist,  # joy_twist
            grasp_down,  # grasp_button
            input_age,  # input_age
            a_user_arr,  # a_user
            _ZERO3 if a_robot is _ZERO_VEC else np.array(a_robot),  # a_robot
            a_out_arr,  # a_out
            v_sent,  # v_sent
            state.v_tcp_base,  # v_measured
            disagreement_angle3(a_out, a_user),  # theta_d
            state.p_tcp,  # p_tcp
            state.quat_tcp,  # quat_tcp
            state.q,  # q
            state.dq,  # dq
            state.gripper_opening,  # gripper_opening
            _PHASE_VALUE[state.grasp_phase],  # grasp_phase
            stale,  # stale_input
            speed_limited,  # speed_limited
            workspace_limited,  # workspace_limited
            goal_limited,  # goal_limited
            halted,  # estop
            holding,  # before_start
            alpha_used,  # alpha_used
            alpha_capped,  # alpha_capped
            self._goal_posterior,  # goal_posterior
            goal_index,  # goal_inferred
            state.p_object,  # p_object
            state.quat_object,  # quat_object
        )
        self.recorder.append(sample)
        self.latest = sample
        self._tick += 1
        t4 = time.perf_counter_ns()
        timing = self.timing
        timing.read_ns, timing.decide_ns = t1 - t0, t2 - t1
        timing.command_ns, timing.record_ns = t3 - t2, t4 - t3
        if report_refusal and refusal is not None and self.on_input_refused is not None:
            self.on_input_refused(t, refusal)
        if self.on_tick is not None:
            self.on_tick(sample)
        return sample

    def _grasp_path_inside(self, p_tcp: Vec3, quat_tcp: FloatArray) -> bool:
        """Whether a grasp started now would keep the TCP in the box (approach and lift).

        The approach axis is the TCP's x axis, from its measured orientation.
        """
        w, x, y, z = quat_tcp.tolist()
        axis = (1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y))
        cfg = self.config
        return grasp_path_inside3(
            p_tcp, axis, cfg.workspace, cfg.grasp_approach_m, cfg.grasp_lift_m
        )

    def run(
        self,
        *,
        duration_s: float | None = None,
        max_ticks: int | None = None,
        until: Callable[[Sample], bool] | None = None,
        stats: RunStats | None = None,
        before_tick: Callable[[float], None] | None = None,
    ) -> RunStats:
        """Tick at ``config.rate_hz`` until a limit, ``until`` or a stop request ends the run.

        A tick that cannot start before its successor's deadline is missed: the
        loop skips to the next deadline rather than bursting to catch up, and
        counts it in ``RunStats.missed_ticks`` (and, when its thread ran for less
        than half of the time since its previous tick started, in
        ``missed_ticks_waiting``). ``before_tick(t)`` runs on the loop's thread
        before each tick (the place to apply requests from other threads). The
        arm is stopped on return, whatever the reason (an exception included).
        """
        stats = stats or RunStats()
        period = self.config.period_s
        # Everything alive now (models, modules, settings) is long-lived: keep the cyclic
        # garbage collector from walking it again and again in the middle of a tick.
        gc.freeze()
        clock = self.clock
        start = clock.now()
        n = 0  # deadline index since start
        # Deadlines inside the run: index i < n_window (every one is ticked or missed).
        n_window = math.inf if duration_s is None else math.ceil((duration_s - 1e-12) / period)
        self._stop.clear()
        # Wall and thread CPU time at the last tick start: when a tick is late and the
        # thread ran for less than half the time since then, it was waiting, not computing.
        wall_prev, cpu_prev = time.perf_counter(), time.thread_time()
        # A simulated clock jumps to each deadline: it is late only when moved past one from
        # outside, and its ticks need no wall and CPU reading (the thread's CPU time is a
        # system call, about a microsecond, every tick). Then the CPU and wall time are those
        # since the last reading (the run's start, or the last late tick).
        every_tick = not isinstance(clock, SimulatedClock)
        # A plain simulated clock (not a subclass with a sleep of its own) is moved here.
        simulated = clock if type(clock) is SimulatedClock else None
        wall, cpu = wall_prev, cpu_prev
        try:
            while not self._stop.is_set():
                if max_ticks is not None and stats.ticks >= max_ticks:
                    break
                if n >= n_window:
                    break
                deadline = start + n * period
                if simulated is not None:  # SimulatedClock.sleep_until and now(), inlined
                    t = simulated._now = max(simulated._now, deadline)
                else:
                    clock.sleep_until(deadline)
                    t = clock.now()
                if every_tick:
                    wall, cpu = time.perf_counter(), time.thread_time()
                late = t - deadline
                if late >= period:
                    if not every_tick:
                        wall, cpu = time.perf_counter(), time.thread_time()
                    skipped = int(min(late // period, n_window - n))
                    stats.missed_ticks += skipped
                    ran_s, span_s = cpu - cpu_prev, wall - wall_prev
                    if ran_s < 0.5 * span_s:
                        stats.missed_ticks_waiting += skipped
                    log.warning(
                        "loop %s: skipped %d tick(s); the thread ran %.2f ms of the "
                        "%.2f ms (wall) since its last tick",
                        _describe_lateness(clock, late),
                        skipped,
                        ran_s * 1e3,
                        span_s * 1e3,
                    )
                    n += skipped
                    late -= skipped * period
                    if n >= n_window:  # the run's time is up: a tick now would lie past it
                        break
                if before_tick is not None:
                    before_tick(t)
                sample = self.tick(t)
                stats.ticks += 1
                stats.tick_starts.append(t)
                stats.lateness.append(late)
                stats.compute_ns.append(self.timing.total_ns)
                wall_prev, cpu_prev = wall, cpu  # unchanged between a simulated clock's readings
                n += 1
                if until is not None and until(sample):
                    break
        finally:
            if self.robot.connected:
                self.robot.stop()
        return stats
