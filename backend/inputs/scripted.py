"""A scripted participant: a seeded, goal-seeking stand-in for a person at the joystick.

It drives the tests and the simulations. Like a person it sees the arm late
(a reaction delay), moves the stick at its own rate, wobbles around the
straight line to the goal (a smooth random perturbation of the direction),
varies its speed and slows down near the goal, presses the grasp button once
it believes the gripper is in place, and turns the dial by a policy of its own.
Everything it does is a pure function of its seed and what it perceives.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from backend.inputs.joystick import DEFAULT_DEADZONE, velocity_to_joystick
from backend.inputs.state import InputState

FloatArray = npt.NDArray[np.float64]
_FLOAT64 = np.dtype(np.float64)


@dataclass(frozen=True)
class DialPolicy:
    """How the scripted participant turns the assistance dial.

    ``hold`` keeps ``initial_alpha``. ``wander`` changes alpha at random moments
    (a Poisson process of ``changes_per_s``) by a normal step of ``step_std``,
    clipped to [0, 1] and rounded to ``resolution`` as a detented dial would be.
    ``schedule`` sets alpha to each ``(offset_s, alpha)`` of ``schedule`` once
    ``offset_s`` seconds have passed since the participant's ``start_t`` (an
    offset of 0: already at its first input), a decision made beforehand (the
    simulated participants of ``backend.simulation``).
    """

    mode: str = "hold"
    initial_alpha: float = 0.5
    changes_per_s: float = 0.3
    step_std: float = 0.2
    resolution: float = 0.05
    schedule: tuple[tuple[float, float], ...] = ()

    def __post_init__(self) -> None:
        if self.mode not in ("hold", "wander", "schedule"):
            raise ValueError(f"dial mode must be 'hold', 'wander' or 'schedule', got {self.mode!r}")
        if not 0.0 <= self.initial_alpha <= 1.0:
            raise ValueError(f"initial_alpha must be in [0, 1], got {self.initial_alpha}")
        offsets = [offset for offset, _ in self.schedule]
        if offsets != sorted(offsets) or any(o < 0 for o in offsets):
            raise ValueError(f"schedule offsets must be >= 0 and in order, got {offsets}")
        if any(not 0.0 <= a <= 1.0 for _, a in self.schedule):
            raise ValueError(f"schedule alphas must be in [0, 1], got {self.schedule}")


@dataclass(frozen=True)
class ParticipantProfile:
    """The participant's habits; the defaults resemble a careful first-time user."""

    reaction_delay_s: float = 0.15
    #: How often the stick is moved (a browser page sends at its frame rate).
    update_rate_hz: float = 60.0
    #: Fraction of full deflection away from the goal, drawn anew every ``speed_period_s``.
    speed_range: tuple[float, float] = (0.6, 1.0)
    speed_period_s: float = 1.5
    #: Standard deviation of the direction perturbation (relative to a unit direction).
    direction_noise: float = 0.15
    #: Correlation time of the perturbation (s).
    noise_tau_s: float = 0.5
    #: The participant slows down linearly inside this distance to the goal (m) ...
    slowdown_radius_m: float = 0.06
    #: ... but never below this fraction of full deflection.
    min_speed_fraction: float = 0.15
    #: Presses grasp once the goal seems this close (m).
    grasp_distance_m: float = 0.006
    #: How long the grasp button is held (s).
    press_duration_s: float = 0.2
    #: When the arm has not begun its grasp this long after a press (s), press again: a
    #: press can be lost (a loop held off for longer than the press, at a high rehearsal
    #: speed), and a person would not wait forever.
    retry_after_s: float = 1.0
    v_max: float = 0.1
    deadzone: float = DEFAULT_DEADZONE
    dial: DialPolicy = field(default_factory=DialPolicy)


class ScriptedParticipant:
    """An ``InputSource`` that seeks ``p_goal`` (m, base frame) from what it perceives.

    Feed it what it sees with ``perceive(t, p_tcp_base, grasp_phase)`` after every
    control tick; the loop samples it with ``read(now)``. Seeing the arm begin its
    grasp (a ``grasp_phase`` other than ``"idle"``) is how it knows its press
    arrived; without it it presses again after ``retry_after_s``. ``silent_after_s`` makes the
    device stop reporting at that time (a cable pulled): ``read`` then keeps
    returning the last input with its old time stamp, which the loop must treat
    as stale. ``start_t`` (s) is the loop time it starts at (0 for a loop of its own).
    """

    def __init__(
        self,
        p_goal: npt.ArrayLike,
        *,
        seed: int,
        profile: ParticipantProfile | None = None,
        silent_after_s: float | None = None,
        start_t: float = 0.0,
    ) -> None:
        self.p_goal = np.asarray(p_goal, dtype=float).reshape(3)
        self.profile = profile or ParticipantProfile()
        self.silent_after_s = silent_after_s
        self._rng = np.random.default_rng(seed)
        self._seen_t: list[float] = []
        self._seen_p: list[FloatArray] = []
        self._state: InputState | None = None
        self._next_update = start_t
        self._noise = (0.0, 0.0, 0.0)
        self._speed = self._draw_speed()
        self._next_speed_change = start_t + self.profile.speed_period_s
        self._alpha = self.profile.dial.initial_alpha
        self._start_t = start_t
        #: The scheduled dial changes not made yet (``schedule`` mode).
        self._dial_pending = list(self.profile.dial.schedule)
        self._pressed_at: float | None = None
        #: When it first saw the arm in its grasp action (loop time, s), if it has.
        self._grasp_seen_t: float | None = None
        self.alpha_changes = 0
        #: Presses after the first (each one after a press the arm did not act on).
        self.grasp_retries = 0

    @property
    def pressed_grasp(self) -> bool:
        """Whether the participant has pressed the grasp button yet."""
        return self._pressed_at is not None

    def perceive(self, t: float, p_tcp_base: npt.ArrayLike, grasp_phase: str | None = None) -> None:
        """Let the participant see the TCP at ``p_tcp_base`` (m) at loop time ``t`` (s).

        ``grasp_phase`` is the arm's grasp phase (``Sample.grasp_phase``); None when
        the caller does not report it.
        """
        seen_t = self._seen_t
        if seen_t and t <= seen_t[-1]:
            return
        if grasp_phase is not None and grasp_phase != "idle" and self._grasp_seen_t is None:
            self._grasp_seen_t = t
        seen_t.append(t)
        # Samples hand over their own copy of the position; anything else is copied here.
        if type(p_tcp_base) is np.ndarray and p_tcp_base.dtype is _FLOAT64:
            self._seen_p.append(p_tcp_base)
        else:
            self._seen_p.append(np.array(p_tcp_base, dtype=float))
        # Forget what is older than the delay needs (keep memory flat on long runs).
        if len(seen_t) > 1024:
            horizon = t - 2.0 * self.profile.reaction_delay_s - 1.0
            if seen_t[0] < horizon:
                cut = bisect.bisect_left(seen_t, horizon)
                del seen_t[:cut], self._seen_p[:cut]

    def read(self, now: float) -> InputState | None:
        """The stick and dial at loop time ``now`` (s)."""
        silent = self.silent_after_s is not None and now >= self.silent_after_s
        while not silent and now >= self._next_update:
            self._state = self._update(self._next_update)
            self._next_update += 1.0 / self.profile.update_rate_hz
        return self._state

    def _perceived(self, t: float) -> FloatArray | None:
        """What the participant believes the TCP position is at time ``t``."""
        if not self._seen_t:
            return None
        i = bisect.bisect_right(self._seen_t, t - self.profile.reaction_delay_s) - 1
        return self._seen_p[max(i, 0)]

    def _draw_speed(self) -> float:
        lo, hi = self.profile.speed_range
        return float(self._rng.uniform(lo, hi))

    def _update(self, t: float) -> InputState:
        prof = self.profile
        dt = 1.0 / prof.update_rate_hz
        # Smooth direction perturbation: an Ornstein-Uhlenbeck process.
        # (On floats: the same operations as on 3-vectors, without numpy's per-call cost.)
        decay = math.exp(-dt / prof.noise_tau_s)
        kick = prof.direction_noise * math.sqrt(1.0 - decay * decay)
        r0, r1, r2 = self._rng.standard_normal(3).tolist()
        n0, n1, n2 = self._noise
        self._noise = (decay * n0 + kick * r0, decay * n1 + kick * r1, decay * n2 + kick * r2)
        if t >= self._next_speed_change:
            self._speed = self._draw_speed()
            self._next_speed_change += prof.speed_period_s
        self._turn_dial(t, dt)

        axes = (0.0, 0.0, 0.0)
        p = self._perceived(t)
        if self._pressed_at is not None and self._press_lost(t):
            self._pressed_at = None  # nothing happened: look again, and press again
            self.grasp_retries += 1
        pressing = self._pressed_at is not None and t - self._pressed_at < prof.press_duration_s
        if p is not None and self._pressed_at is None:
            to_goal = self.p_goal - p
            dist = math.sqrt(to_goal.dot(to_goal))  # == np.linalg.norm(to_goal)
            if dist <= prof.grasp_distance_m:
                self._pressed_at = t
                pressing = True
            else:
                g0, g1, g2 = to_goal.tolist()
                n0, n1, n2 = self._noise
                e0, e1, e2 = g0 / dist + n0, g1 / dist + n1, g2 / dist + n2
                direction = np.array((e0, e1, e2))
                norm = math.sqrt(direction.dot(direction))  # == np.linalg.norm(direction)
                fraction = self._speed * min(1.0, dist / prof.slowdown_radius_m)
                fraction = max(fraction, prof.min_speed_fraction)
                d0, d1, d2 = e0 / norm, e1 / norm, e2 / norm
                v_max = prof.v_max
                axes = velocity_to_joystick(
                    (d0 * fraction * v_max, d1 * fraction * v_max, d2 * fraction * v_max),
                    v_max=v_max,
                    deadzone=prof.deadzone,
                )
        return InputState(
            x=axes[0], y=axes[1], twist=axes[2], grasp=pressing, alpha=self._alpha, t_read=t
        )

    def _press_lost(self, t: float) -> bool:
        """Has the arm, as perceived at ``t``, failed to begin its grasp after the press?"""
        assert self._pressed_at is not None
        if t - self._pressed_at < self.profile.retry_after_s:
            return False
        seen = self._grasp_seen_t
        return seen is None or seen > t - self.profile.reaction_delay_s

    def _turn_dial(self, t: float, dt: float) -> None:
        dial = self.profile.dial
        if dial.mode == "schedule":
            while self._dial_pending and t - self._start_t >= self._dial_pending[0][0] - 1e-9:
                _, target = self._dial_pending.pop(0)
                if target != self._alpha:
                    self._alpha = target
                    self.alpha_changes += 1
            return
        if dial.mode != "wander":
            return
        if self._rng.random() < dial.changes_per_s * dt:
            target = self._alpha + self._rng.normal(0.0, dial.step_std)
            target = round(min(1.0, max(0.0, target)) / dial.resolution) * dial.resolution
            target = min(1.0, max(0.0, round(target, 6)))
            if target != self._alpha:
                self._alpha = target
                self.alpha_changes += 1
