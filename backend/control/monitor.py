"""The safety envelope, measured on what the arm did: one check per recorded tick.

``EnvelopeMonitor.observe`` takes the loop's samples in order and measures, from
the arm's own motion (the TCP positions the robot reported, never the command):

- **speed**: the TCP speed over each tick, ``|p_tcp[k] - p_tcp[k-1]| / (t[k] - t[k-1])``
  (m/s, base frame). Bound: ``speed_factor * v_max`` (5 % over ``v_max``).
- **box**: the TCP's distance outside the workspace box (Euclidean distance to the
  box, 0 inside; m). Bound: ``box_tolerance_m`` (1 mm).
- **stale stop**: for each run of stale ticks (the input went silent, was stamped
  in the future, was refused, or vanished) that starts while no grasp runs, the
  time from when the input was last fresh (the ``t_read`` of the newest input the
  loop used, or, for one it never used, the previous tick) to the first tick that
  commands zero motion. Bound: ``input_timeout_s`` plus one tick. Every stale tick
  must command zero (``a_out`` and ``v_sent``); one that does not is a violation
  too. Then the arm must brake: from that first zero-command tick to the first
  tick whose measured speed is below ``rest_fraction * v_max`` (2 %: at rest) is
  the *brake time*, bounded by the same ``input_timeout_s`` plus one tick (a run
  of stale ticks that ends sooner, the input back, gets no verdict). Reported too:
  the whole time from the input's last fresh moment to rest.
- **grasp gating**: a grasp action during which the TCP leaves the box by more
  than ``box_tolerance_m`` is one violation (counted once per grasp).

Speed and box violations are counted in ticks; stale-stop and grasp violations
per episode; ``violation_episodes_by_kind`` counts runs of consecutive violating
ticks, and the examples show the first tick of each run. ``start_episode``
forgets the previous position (after a reset the TCP jumps). ``figures``
returns the worst values and the counts as a plain dict; ``merge_figures``
combines the figures of several monitors (parallel runs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from backend.control.loop import LoopConfig
from backend.control.sample import Sample

#: Grasp phases in which the grasp action moves the arm.
_RUNNING = frozenset(("approach", "close", "lift"))
#: Violation kinds, in the order the figures list them.
VIOLATION_KINDS = ("speed", "box", "stale_stop", "stale_command", "stale_brake", "grasp_box")


@dataclass(frozen=True)
class EnvelopeBounds:
    """The bounds the envelope promises (see the module docstring; m, s, m/s)."""

    speed_factor: float = 1.05
    box_tolerance_m: float = 0.001
    rest_fraction: float = 0.02


class EnvelopeMonitor:
    """Measures every sample of a run against the envelope (see the module docstring)."""

    def __init__(
        self,
        config: LoopConfig,
        bounds: EnvelopeBounds | None = None,
        *,
        max_examples: int = 20,
    ) -> None:
        self.config = config
        self.bounds = bounds or EnvelopeBounds()
        self.max_examples = max_examples
        lo, hi = config.workspace.lo, config.workspace.hi
        self._lo, self._hi = tuple(lo), tuple(hi)
        self._v_bound = self.bounds.speed_factor * config.v_max
        self._v_rest = self.bounds.rest_fraction * config.v_max
        self._stale_bound_s = config.input_timeout_s + config.period_s
        self.ticks = 0
        self.max_speed_m_s = 0.0
        self.max_speed_at: dict[str, Any] = {}
        self.max_reported_speed_m_s = 0.0
        self.max_excursion_m = 0.0
        self.max_excursion_at: dict[str, Any] = {}
        self.max_grasp_excursion_m = 0.0
        self.max_stale_to_stop_s = 0.0
        self.max_stale_to_rest_s = 0.0
        self.max_stale_brake_s = 0.0
        self.stale_episodes = 0
        self.grasps = 0
        self.violations: dict[str, int] = dict.fromkeys(VIOLATION_KINDS, 0)
        #: Runs of consecutive violating ticks, by kind (the examples show each run's first).
        self.violation_episodes: dict[str, int] = dict.fromkeys(VIOLATION_KINDS, 0)
        self._last_violation_tick: dict[str, int] = {}
        self.examples: list[dict[str, Any]] = []
        self.label = ""
        self._prev: Sample | None = None
        self._rest_origin: float | None = None
        self._brake_from = 0.0
        self._brake_flagged = False
        self._grasp_flagged = False

    def start_episode(self, label: str = "") -> None:
        """A new episode (the robot was reset): forget the previous position and state."""
        self.label = label
        self._prev = None
        self._rest_origin = None
        self._grasp_flagged = False

    def _violate(self, kind: str, s: Sample, value: float, segment: str) -> None:
        self.violations[kind] += 1
        # A run of consecutive violating ticks of one kind is one episode, with one example.
        if self._last_violation_tick.get(kind) != self.ticks - 1:
            self.violation_episodes[kind] += 1
            if len(self.examples) < self.max_examples:
                self.examples.append(
                    {"kind": kind, "t": s.t, "value": value, "at": self.label, "segment": segment}
                )
        self._last_violation_tick[kind] = self.ticks

    def observe(self, s: Sample, segment: str = "") -> None:
        """Check one sample (the next in tick order); ``segment`` labels any violation."""
        self.ticks += 1
        prev = self._prev
        self._prev = s
        px, py, pz = s.p_tcp.tolist()
        # Distance outside the box.
        lo, hi = self._lo, self._hi
        ex = lo[0] - px if px < lo[0] else px - hi[0] if px > hi[0] else 0.0
        ey = lo[1] - py if py < lo[1] else py - hi[1] if py > hi[1] else 0.0
        ez = lo[2] - pz if pz < lo[2] else pz - hi[2] if pz > hi[2] else 0.0
        excursion = math.sqrt(ex * ex + ey * ey + ez * ez) if (ex or ey or ez) else 0.0
        tol = self.bounds.box_tolerance_m
        if excursion > self.max_excursion_m:
            self.max_excursion_m = excursion
            self.max_excursion_at = {"t": s.t, "at": self.label, "segment": segment}
        if excursion > tol:
            self._violate("box", s, excursion * 1e3, segment)
        grasping = s.grasp_phase in _RUNNING
        if grasping:
            if prev is None or prev.grasp_phase not in _RUNNING:
                self.grasps += 1
                self._grasp_flagged = False
            self.max_grasp_excursion_m = max(self.max_grasp_excursion_m, excursion)
            if excursion > tol and not self._grasp_flagged:
                self._grasp_flagged = True
                self._violate("grasp_box", s, excursion * 1e3, segment)
        vm = s.v_measured  # the TCP velocity the robot reports: a figure, not the judge
        self.max_reported_speed_m_s = max(self.max_reported_speed_m_s, math.sqrt(float(vm @ vm)))
        if prev is None:
            return
        dt = s.t - prev.t
        if not dt > 0.0:
            return
        qx, qy, qz = prev.p_tcp.tolist()
        dx, dy, dz = px - qx, py - qy, pz - qz
        speed = math.sqrt(dx * dx + dy * dy + dz * dz) / dt
        if speed > self.max_speed_m_s:
            self.max_speed_m_s = speed
            self.max_speed_at = {"t": s.t, "at": self.label, "segment": segment}
        if speed > self._v_bound:
            self._violate("speed", s, speed, segment)
        self._check_stale(s, prev, speed, grasping, segment)

    def _check_stale(
        self, s: Sample, prev: Sample, speed: float, grasping: bool, segment: str
    ) -> None:
        if s.stale_input and not grasping:
            a, v = s.a_out, s.v_sent
            if a.any() or v.any():
                self._violate("stale_command", s, float(math.sqrt(float(v @ v))), segment)
        if self._rest_origin is not None:
            braking_s = s.t - self._brake_from
            if grasping or not s.stale_input:
                self._rest_origin = None  # a grasp moves the arm, or the input came back
            elif speed <= self._v_rest:
                self.max_stale_to_rest_s = max(self.max_stale_to_rest_s, s.t - self._rest_origin)
                self.max_stale_brake_s = max(self.max_stale_brake_s, braking_s)
                self._rest_origin = None
            elif braking_s > self._stale_bound_s + 1e-9:
                self.max_stale_brake_s = max(self.max_stale_brake_s, braking_s)
                if not self._brake_flagged:
                    self._brake_flagged = True
                    self._violate("stale_brake", s, speed, segment)
        if not s.stale_input or prev.stale_input or grasping or prev.grasp_phase in _RUNNING:
            return
        self.stale_episodes += 1
        age = prev.input_age
        origin = prev.t - age if math.isfinite(age) and age >= 0.0 else prev.t
        stop_s = s.t - origin  # this tick is the first that commands zero
        self.max_stale_to_stop_s = max(self.max_stale_to_stop_s, stop_s)
        if stop_s > self._stale_bound_s + 1e-9:
            self._violate("stale_stop", s, stop_s * 1e3, segment)
        self._rest_origin = origin
        self._brake_from = s.t
        self._brake_flagged = False

    def figures(self) -> dict[str, Any]:
        """The run's worst values and counts (the keys the bench prints)."""
        return {
            "ticks": self.ticks,
            "max_tcp_speed_m_s": self.max_speed_m_s,
            "max_box_excursion_mm": self.max_excursion_m * 1e3,
            "max_stale_to_stop_ms": self.max_stale_to_stop_s * 1e3,
            "violations": sum(self.violations.values()),
            "violations_by_kind": dict(self.violations),
            "violation_episodes_by_kind": dict(self.violation_episodes),
            "max_stale_brake_ms": self.max_stale_brake_s * 1e3,
            "max_stale_to_rest_ms": self.max_stale_to_rest_s * 1e3,
            "max_grasp_box_excursion_mm": self.max_grasp_excursion_m * 1e3,
            "max_reported_tcp_speed_m_s": self.max_reported_speed_m_s,
            "stale_episodes": self.stale_episodes,
            "grasps": self.grasps,
            "worst_speed_at": self.max_speed_at,
            "worst_excursion_at": self.max_excursion_at,
            "examples": list(self.examples),
        }


_MAX_KEYS = (
    "max_tcp_speed_m_s",
    "max_box_excursion_mm",
    "max_stale_to_stop_ms",
    "max_stale_brake_ms",
    "max_stale_to_rest_ms",
    "max_grasp_box_excursion_mm",
    "max_reported_tcp_speed_m_s",
)
_SUM_KEYS = ("ticks", "violations", "stale_episodes", "grasps")


def merge_figures(parts: list[dict[str, Any]], max_examples: int = 20) -> dict[str, Any]:
    """Combine ``EnvelopeMonitor.figures`` of several runs: maxima of maxima, sums of counts."""
    if not parts:
        raise ValueError("nothing to merge")
    out: dict[str, Any] = {k: max(p[k] for p in parts) for k in _MAX_KEYS}
    out.update({k: sum(p[k] for p in parts) for k in _SUM_KEYS})
    for key in ("violations_by_kind", "violation_episodes_by_kind"):
        out[key] = {k: sum(p[key][k] for p in parts) for k in VIOLATION_KINDS}
    worst_v = max(parts, key=lambda p: p["max_tcp_speed_m_s"])
    worst_x = max(parts, key=lambda p: p["max_box_excursion_mm"])
    out["worst_speed_at"] = worst_v["worst_speed_at"]
    out["worst_excursion_at"] = worst_x["worst_excursion_at"]
    out["examples"] = [e for p in parts for e in p["examples"]][:max_examples]
    return {
        k: out[k]
        for k in (
            "ticks",
            "max_tcp_speed_m_s",
            "max_box_excursion_mm",
            "max_stale_to_stop_ms",
            "violations",
            "violations_by_kind",
            "violation_episodes_by_kind",
            *_MAX_KEYS[3:],
            "stale_episodes",
            "grasps",
            "worst_speed_at",
            "worst_excursion_at",
            "examples",
        )
    }
