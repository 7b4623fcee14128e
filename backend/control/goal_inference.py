"""Which candidate goal the user is heading for, from the joystick alone (pure functions).

A recursive Bayesian filter over N candidate goals (2 or 3 objects on the
table), as in ADA's and Jain & Argall's intent recognition: the likelihood of
the user's command ``a_user`` under goal i comes from the angle ``theta_i``
between ``a_user`` and the direction from the TCP to goal i,

    L_i = exp(evidence_rate_per_s * dt * cos(theta_i)),

a von Mises density of the angle raised to the tick's share of a second, so
the evidence gathered per second does not depend on the loop's rate. Before
each update the belief leaks toward uniform at ``switch_rate_per_s`` (a
hidden-Markov prior: the user may change their mind at that rate), which keeps
every posterior strictly inside (0, 1) and lets the filter follow a switch:

    prior_i     = (1 - h dt) P_i + h dt / N
    posterior_i = prior_i L_i / sum_j prior_j L_j.

A tick without a user command carries no evidence (the posterior only leaks). A
goal the TCP is already at (within ``goal_tol_m``) has no direction: its angle
counts as neutral (cos = 0).

``inferred_goal`` picks the most likely goal once its posterior passes
``threshold``; below it the robot gives no assistance (``a_robot`` zero).

Positions are in the robot's base frame (m), commands in m/s, times in s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from backend.control.arbitration import Vec3

#: Most candidates a trial can have (the samples table keeps one column per candidate).
MAX_GOALS = 3


@dataclass(frozen=True)
class GoalInferenceConfig:
    """The filter's settings: how fast evidence accrues and how sure it must be."""

    #: Concentration of the angle likelihood per second of pointing (1/s).
    evidence_rate_per_s: float = 8.0
    #: Rate at which the belief leaks toward uniform: how fast a change of mind is allowed (1/s).
    switch_rate_per_s: float = 0.5
    #: Posterior the most likely goal must pass before the robot assists toward it.
    threshold: float = 0.8
    #: Within this distance of a goal its direction is undefined (m).
    goal_tol_m: float = 0.005

    def __post_init__(self) -> None:
        checks = {
            "evidence_rate_per_s": self.evidence_rate_per_s > 0,
            "switch_rate_per_s": self.switch_rate_per_s > 0,
            "threshold": 0.0 < self.threshold < 1.0,
            "goal_tol_m": self.goal_tol_m >= 0,
        }
        bad = [
            name for name, ok in checks.items() if not (ok and math.isfinite(getattr(self, name)))
        ]
        if bad:
            values = ", ".join(f"{n}={getattr(self, n)!r}" for n in bad)
            raise ValueError(f"invalid goal inference settings: {values}")


def check_goals(goals: Sequence[Vec3]) -> tuple[Vec3, ...]:
    """``goals`` as 2..MAX_GOALS finite 3-vectors, or ``ValueError``."""
    out = tuple(tuple(float(c) for c in g) for g in goals)
    if not 2 <= len(out) <= MAX_GOALS:
        raise ValueError(f"goal inference needs 2 to {MAX_GOALS} candidate goals, got {len(out)}")
    for g in out:
        if len(g) != 3 or not all(math.isfinite(c) for c in g):
            raise ValueError(f"a candidate goal must be 3 finite numbers (m), got {g!r}")
    return out  # type: ignore[return-value]


def uniform_posterior(n_goals: int) -> tuple[float, ...]:
    """The belief before any evidence: every candidate equally likely."""
    return tuple(1.0 / n_goals for _ in range(n_goals))


def update_posterior(
    posterior: Sequence[float],
    p_tcp: Vec3,
    a_user: Vec3,
    goals: Sequence[Vec3],
    dt_s: float,
    config: GoalInferenceConfig,
) -> tuple[float, ...]:
    """One recursive update of ``posterior`` over ``goals`` after ``dt_s`` of ``a_user``.

    See the module docstring for the model. ``posterior`` must sum to 1 with
    every entry in (0, 1); the result does too.
    """
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"dt_s must be a positive time step (s), got {dt_s!r}")
    n = len(goals)
    leak = min(1.0, config.switch_rate_per_s * dt_s)
    prior = [(1.0 - leak) * p + leak / n for p in posterior]
    ux, uy, uz = a_user
    speed = math.sqrt(ux * ux + uy * uy + uz * uz)
    if speed == 0.0:
        total = sum(prior)
        return tuple(p / total for p in prior)
    gain = config.evidence_rate_per_s * dt_s
    log_like = []
    for gx, gy, gz in goals:
        dx, dy, dz = gx - p_tcp[0], gy - p_tcp[1], gz - p_tcp[2]
        dist = math.sqrt(dx * dx + dy * dy + dz * dz)
        cos_theta = (
            0.0 if dist <= config.goal_tol_m else (ux * dx + uy * dy + uz * dz) / (speed * dist)
        )
        log_like.append(gain * cos_theta)
    top = max(log_like)  # exp of differences: no overflow whatever the gain
    weighted = [p * math.exp(ll - top) for p, ll in zip(prior, log_like, strict=True)]
    total = sum(weighted)
    return tuple(w / total for w in weighted)


def inferred_goal(posterior: Sequence[float], threshold: float) -> int | None:
    """Index of the most likely goal if its posterior is above ``threshold``, else None."""
    best = max(range(len(posterior)), key=posterior.__getitem__)
    return best if posterior[best] > threshold else None
