"""The simulated participant's parameters: a TOML profile, checked field by field.

Every number the simulated people are drawn from lives here, with its unit.
``SimulationProfile()`` holds the defaults (``soalab simulate cohort
--print-profile`` prints them as TOML); ``load_profile(path)`` reads a file whose
tables and keys are those of the defaults (any may be left out), and refuses a
bad value with a message that names the field, e.g. ``perception.lapse_rate``.

Participant-level parameters are drawn once per participant (a mean and a
spread across people); trial-level ones anew in every trial.
"""

from __future__ import annotations

import itertools
import tomllib
from pathlib import Path
from typing import Annotated, Final

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from backend.study.instruments import SOA

Probability = Annotated[float, Field(ge=0.0, le=1.0)]
Alpha = Annotated[float, Field(ge=0.0, le=1.0)]
NonNegative = Annotated[float, Field(ge=0.0)]
Positive = Annotated[float, Field(gt=0.0)]

#: The SoA instrument's item ids, in its order.
SOA_ITEM_IDS: Final[tuple[str, ...]] = tuple(item.id for item in SOA.items)


class ProfileError(ValueError):
    """A profile file that cannot be used; the message names the field and what is allowed."""


class _Section(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class JoystickProfile(_Section):
    """The stick (``backend.inputs.scripted.ParticipantProfile``), varied per participant.

    Each participant's reaction delay and direction noise are drawn from a
    normal distribution (mean, spread across people), clipped to the bounds.
    """

    reaction_delay_s_mean: Positive = 0.15
    reaction_delay_s_sd: NonNegative = 0.04
    reaction_delay_s_min: Positive = 0.08
    #: Direction wobble (std of the perturbation of a unit direction).
    direction_noise_mean: NonNegative = 0.2
    direction_noise_sd: NonNegative = 0.08
    #: Fraction of full deflection away from the goal: the participant's band is
    #: [speed_low, speed_high], speed_low drawn per participant.
    speed_low_mean: Probability = 0.6
    speed_low_sd: NonNegative = 0.1
    speed_high: Probability = 1.0


class DialProfile(_Section):
    """The dial in dial trials (assistive training, final training, preference study).

    Per participant: a preferred alpha (one of ``preferred_alpha_levels`` with
    ``preferred_alpha_weights``) and a chance of touching the dial in a trial
    (drawn from a beta distribution with mean ``touch_probability_mean`` and
    concentration ``touch_probability_concentration``; a participant who
    prefers the dial's start never touches it). Per trial: touched or not; if
    touched, set before the start (at its first input, ``before_start_share``)
    or during it after an exponential wait (``change_delay_s_mean``), and once
    more with ``second_change_probability``. A change made during the trial is,
    with ``nudge_share``, a small turn of ``nudge_steps`` detents either way
    instead of a turn to the preferred alpha (a try, not a preference).
    """

    preferred_alpha_levels: tuple[Alpha, ...] = (0.0, 0.5, 0.75, 1.0)
    preferred_alpha_weights: tuple[NonNegative, ...] = (0.14, 0.2, 0.08, 0.58)
    touch_probability_mean: Probability = 0.72
    touch_probability_concentration: Positive = 4.0
    before_start_share: Probability = 0.42
    change_delay_s_mean: Positive = 3.0
    second_change_probability: Probability = 0.05
    nudge_share: Probability = 0.35
    nudge_steps: Annotated[int, Field(ge=1, le=20)] = 1
    #: The dial's detent (alpha steps).
    resolution: Positive = 0.05

    @model_validator(mode="after")
    def _weights_match_levels(self) -> DialProfile:
        if len(self.preferred_alpha_levels) != len(self.preferred_alpha_weights):
            raise ValueError(
                "preferred_alpha_weights needs one weight per level of preferred_alpha_levels "
                f"({len(self.preferred_alpha_levels)}), got {len(self.preferred_alpha_weights)}"
            )
        if not sum(self.preferred_alpha_weights) > 0:
            raise ValueError("preferred_alpha_weights must not all be 0")
        return self


class PerceptionProfile(_Section):
    """The perception judgement: "which trial had more assistance?".

    The chance of noticing a difference Δ is a Weibull psychometric function,
    ``(1 - lapse_rate) * (1 - 2 ** -((Δ / jnd) ** slope))``: half of the
    non-lapsing judgements notice a Δ of one just-noticeable difference. A
    noticed difference is named the right way round; an unnoticed one is
    answered "equal" (unsure). A lapse answers at random. The JND is drawn per
    participant from a log-normal distribution (median ``jnd_median``).
    """

    jnd_median: Positive = 0.17
    jnd_log_sd: NonNegative = 0.3
    slope: Positive = 2.5
    lapse_rate: Probability = 0.15


class SoaItemProfile(_Section):
    """One SoA item's latent score: intercept + slope on alpha + slope on the trial's θd."""

    intercept: float = 4.6
    slope_alpha: float = -2.6
    slope_theta_d_per_rad: float = -0.5


class SoaProfile(_Section):
    """The four SoA answers: an ordinal model per item.

    latent = participant intercept (normal, ``participant_sd``) + the item's
    intercept + slope_alpha * α + slope_theta_d_per_rad * θd (rad, the rated
    trial's mean) + noise (normal, ``noise_sd``), cut at ``cut_points`` into the
    agreement 1-5. Intended is worded negatively: its raw answer (what the
    tablet stores, before reverse-coding) is 6 minus the agreement.
    """

    participant_sd: NonNegative = 0.45
    noise_sd: NonNegative = 0.7
    cut_points: tuple[float, float, float, float] = (1.5, 2.5, 3.5, 4.5)
    obey: SoaItemProfile = SoaItemProfile(intercept=4.5, slope_alpha=-2.6)
    control: SoaItemProfile = SoaItemProfile(intercept=4.6, slope_alpha=-2.9)
    intended: SoaItemProfile = SoaItemProfile(intercept=4.3, slope_alpha=-2.1)
    movement: SoaItemProfile = SoaItemProfile(intercept=4.5, slope_alpha=-2.7)

    @model_validator(mode="after")
    def _cuts_increase(self) -> SoaProfile:
        cuts = self.cut_points
        if any(b <= a for a, b in itertools.pairwise(cuts)):
            raise ValueError(f"cut_points must increase, got {list(cuts)}")
        return self

    def item(self, item_id: str) -> SoaItemProfile:
        """The profile of SoA item ``item_id``."""
        value = getattr(self, item_id)
        assert isinstance(value, SoaItemProfile)
        return value


class SimulationProfile(_Section):
    """Everything a simulated participant is drawn from (see the module docstring)."""

    joystick: JoystickProfile = JoystickProfile()
    dial: DialProfile = DialProfile()
    perception: PerceptionProfile = PerceptionProfile()
    soa: SoaProfile = SoaProfile()


assert set(SOA_ITEM_IDS) == {"obey", "control", "intended", "movement"}


def _field_path(loc: tuple[int | str, ...]) -> str:
    return ".".join(str(p) for p in loc)


def parse_profile(data: dict[str, object], source: str = "profile") -> SimulationProfile:
    """A checked profile from plain data; ``ProfileError`` naming each bad field."""
    try:
        return SimulationProfile.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(
            f"{_field_path(e['loc']) or '(top level)'}: {e['msg']}" for e in exc.errors()
        )
        raise ProfileError(f"{source}: {problems}") from None


def load_profile(path: Path) -> SimulationProfile:
    """The profile in TOML file ``path`` (keys left out keep their defaults)."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ProfileError(f"cannot read the profile {path}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"{path} is not valid TOML: {exc}") from None
    return parse_profile(data, str(path))


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")  # pragma: no cover - the models hold numbers


def profile_toml(profile: SimulationProfile) -> str:
    """``profile`` as a TOML document that ``load_profile`` reads back to the same profile."""
    lines = ["# SoA Lab simulated participant profile (soalab simulate cohort --profile FILE)"]

    def table(name: str, model: BaseModel) -> None:
        scalars: dict[str, object] = {}
        subtables: dict[str, BaseModel] = {}
        for key in type(model).model_fields:
            value = getattr(model, key)
            (subtables if isinstance(value, BaseModel) else scalars)[key] = value
        lines.append("")
        lines.append(f"[{name}]")
        doc = (type(model).__doc__ or "").strip().splitlines()
        if doc:
            lines.insert(len(lines) - 1, f"# {doc[0]}")
        lines.extend(f"{key} = {_toml_value(value)}" for key, value in scalars.items())
        for key, value in subtables.items():
            table(f"{name}.{key}", value)

    for section in type(profile).model_fields:
        table(section, getattr(profile, section))
    return "\n".join(lines) + "\n"
