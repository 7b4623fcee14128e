"""One simulated participant: a seeded person with a joystick, a dial, a judgement and opinions.

``SimulatedParticipant(seed, profile)`` draws the person's traits once from
the profile (``backend.simulation.profile``): reaction delay, direction
noise, speed band, preferred alpha, how readily they touch the dial, their
just-noticeable difference of assistance and their SoA intercept. Everything
it does afterwards is a pure function of ``seed``, the profile and what it is
asked about: each trial, survey screen and questionnaire draws from a random
stream of its own, keyed by the step's id and attempt (SHA-256, not Python's
``hash``), so the answers of one participant do not depend on the order in
which anything else happened, nor on which worker ran it.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from typing import Final

import numpy as np

from backend.inputs.scripted import DialPolicy, ParticipantProfile, ScriptedParticipant
from backend.simulation.profile import SOA_ITEM_IDS, SimulationProfile
from backend.study.instruments import DECLINED, SOA
from backend.study.plan import PerceptionRound
from backend.vocabulary import PerceptionAnswer

#: The paper's participants (Section "Participants"), as the demographics answers'
#: shares; the rest of each item's categories are not drawn.
DEMOGRAPHIC_SHARES: Final[dict[str, dict[str, float]]] = {
    "age_range": {"18-24": 0.58, "25-30": 0.25, "31-35": 0.04, "41-45": 0.04, "66-plus": 0.08},
    "gender": {"woman": 0.46, "man": 0.54},
    "race_ethnicity": {"asian": 0.67, "white": 0.21, "black": 0.04, "multiple": 0.08},
}
#: Share of demographics items declined ("Prefer not to say").
DECLINE_SHARE: Final = 0.02


def stream(seed: int, *keys: object) -> np.random.Generator:
    """A random stream of its own for ``seed`` and ``keys`` (the same on every machine)."""
    digest = hashlib.sha256("/".join(map(str, (seed, *keys))).encode()).digest()
    words = [int.from_bytes(digest[i : i + 4], "little") for i in range(0, 32, 4)]
    return np.random.default_rng(np.random.SeedSequence(words))


@dataclass(frozen=True)
class Traits:
    """What a participant is like: drawn once from the profile."""

    reaction_delay_s: float
    direction_noise: float
    speed_low: float
    preferred_alpha: float
    touch_probability: float
    jnd: float
    soa_intercept: float


def draw_traits(seed: int, profile: SimulationProfile) -> Traits:
    """The traits of participant ``seed``."""
    rng = stream(seed, "traits")
    joy, dial, perc, soa = profile.joystick, profile.dial, profile.perception, profile.soa
    weights = np.asarray(dial.preferred_alpha_weights, dtype=float)
    preferred = float(
        rng.choice(np.asarray(dial.preferred_alpha_levels), p=weights / weights.sum())
    )
    m, k = dial.touch_probability_mean, dial.touch_probability_concentration
    touch = float(rng.beta(max(m * k, 1e-9), max((1 - m) * k, 1e-9))) if 0 < m < 1 else m
    return Traits(
        reaction_delay_s=max(
            joy.reaction_delay_s_min,
            float(rng.normal(joy.reaction_delay_s_mean, joy.reaction_delay_s_sd)),
        ),
        direction_noise=max(
            0.0, float(rng.normal(joy.direction_noise_mean, joy.direction_noise_sd))
        ),
        speed_low=min(
            joy.speed_high,
            max(0.2, float(rng.normal(joy.speed_low_mean, joy.speed_low_sd))),
        ),
        preferred_alpha=preferred,
        touch_probability=touch,
        jnd=float(perc.jnd_median * math.exp(rng.normal(0.0, perc.jnd_log_sd))),
        soa_intercept=float(rng.normal(0.0, soa.participant_sd)),
    )


def p_notice(delta: float, jnd: float, slope: float, lapse_rate: float) -> float:
    """The chance that a difference of assistance ``delta`` is noticed (Weibull, with lapses)."""
    if delta <= 0:
        return 0.0
    return (1.0 - lapse_rate) * (1.0 - 2.0 ** (-((delta / jnd) ** slope)))


def agreement(latent: float, cut_points: tuple[float, ...]) -> int:
    """A latent score cut into the 5-point agreement (1 below the first cut point)."""
    return 1 + sum(1 for c in cut_points if latent > c)


class SimulatedParticipant:
    """A seeded simulated person (see the module docstring)."""

    def __init__(self, seed: int, profile: SimulationProfile | None = None) -> None:
        self.seed = seed
        self.profile = profile or SimulationProfile()
        self.traits = draw_traits(seed, self.profile)

    # -- the trials ---------------------------------------------------------------------

    def dial_schedule(
        self, step_id: str, attempt: int, initial_alpha: float
    ) -> tuple[tuple[float, float], ...]:
        """This trial's dial changes: ``(seconds after the start, alpha)``, in order."""
        dial, traits = self.profile.dial, self.traits
        rng = stream(self.seed, "dial", step_id, attempt)
        preferred = traits.preferred_alpha
        if abs(preferred - initial_alpha) < 1e-9 or rng.random() >= traits.touch_probability:
            return ()
        if rng.random() < dial.before_start_share:
            return ((0.0, preferred),)
        t = float(rng.exponential(dial.change_delay_s_mean))
        if rng.random() < dial.nudge_share:
            step = dial.nudge_steps * dial.resolution * (1 if rng.random() < 0.5 else -1)
            target = _detent(initial_alpha + step, dial.resolution)
        else:
            target = preferred
        changes = [(t, target)]
        if rng.random() < dial.second_change_probability:
            t2 = t + float(rng.exponential(dial.change_delay_s_mean))
            back = _detent(target + (initial_alpha - target) / 2, dial.resolution)
            changes.append((t2, back))
        return tuple(changes)

    def stick(
        self,
        step_id: str,
        attempt: int,
        p_goal_base_m: np.ndarray,
        *,
        start_t: float,
        v_max_m_s: float,
        dial_trial: bool,
        initial_alpha: float,
    ) -> ScriptedParticipant:
        """The input source that drives this trial (its stick, its grasp button, its dial)."""
        traits = self.traits
        schedule = self.dial_schedule(step_id, attempt, initial_alpha) if dial_trial else ()
        profile = ParticipantProfile(
            reaction_delay_s=traits.reaction_delay_s,
            speed_range=(traits.speed_low, self.profile.joystick.speed_high),
            direction_noise=traits.direction_noise,
            v_max=v_max_m_s,
            dial=DialPolicy(
                mode="schedule" if schedule else "hold",
                initial_alpha=initial_alpha,
                resolution=self.profile.dial.resolution,
                schedule=schedule,
            ),
        )
        seed = int(stream(self.seed, "stick", step_id, attempt).integers(0, 2**63))
        return ScriptedParticipant(p_goal_base_m, seed=seed, profile=profile, start_t=start_t)

    # -- the tablet ---------------------------------------------------------------------

    def perception_answer(self, perception_round: PerceptionRound) -> str:
        """The answer to "Which trial had more assistance?" after ``perception_round``."""
        perc = self.profile.perception
        rng = stream(self.seed, "perception", perception_round.round)
        choices = (PerceptionAnswer.FIRST, PerceptionAnswer.SECOND, PerceptionAnswer.EQUAL)
        if rng.random() < perc.lapse_rate:
            return str(choices[int(rng.integers(0, 3))])
        noticed = rng.random() < p_notice(perception_round.delta, self.traits.jnd, perc.slope, 0.0)
        if not noticed:
            return str(PerceptionAnswer.EQUAL)
        return str(perception_round.correct_answer)

    def soa_answers(
        self, round_number: int, alpha: float, theta_d_mean_rad: float | None
    ) -> dict[str, str]:
        """The four SoA items' raw answers about a trial at ``alpha`` with mean θd (rad).

        Intended is given as a person gives it: agreement with its negative
        wording, so the raw answer is 6 minus the agreement of the latent SoA.
        """
        soa = self.profile.soa
        rng = stream(self.seed, "soa", round_number)
        theta = (
            0.0
            if theta_d_mean_rad is None or not math.isfinite(theta_d_mean_rad)
            else theta_d_mean_rad
        )
        out = {}
        for item in SOA.items:
            p = soa.item(item.id)
            latent = (
                self.traits.soa_intercept
                + p.intercept
                + p.slope_alpha * alpha
                + p.slope_theta_d_per_rad * theta
                + float(rng.normal(0.0, soa.noise_sd))
            )
            score = agreement(latent, soa.cut_points)
            out[item.id] = str(6 - score if item.reverse else score)
        assert tuple(out) == SOA_ITEM_IDS
        return out

    def demographics(self) -> dict[str, str]:
        """The demographics questionnaire's answers (drawn from the paper's shares)."""
        rng = stream(self.seed, "demographics")
        out = {}
        for item_id, shares in DEMOGRAPHIC_SHARES.items():
            values = list(shares)
            p = np.asarray([shares[v] for v in values])
            value = str(values[int(rng.choice(len(values), p=p / p.sum()))])
            out[item_id] = DECLINED if rng.random() < DECLINE_SHARE else value
        return out


def _detent(alpha: float, resolution: float) -> float:
    """``alpha`` clipped to [0, 1] and rounded to the dial's detent."""
    return min(1.0, max(0.0, round(round(min(1.0, max(0.0, alpha)) / resolution) * resolution, 6)))
