"""The study's questionnaires, each versioned by a hash of its content.

Three instruments are shown on the participant's tablet (``INSTRUMENTS``):

- ``demographics``: age range, gender and race/ethnicity, with the categories
  the paper reports; every item may be declined ("Prefer not to say").
- ``perception``: after each perception-test round, "Which trial had more
  assistance?".
- ``soa``: the paper's Table I, four 5-point Likert items about the round's
  second trial; ``intended`` is reverse-coded.

An answer is stored as the option's ``value`` (a short ASCII string) together
with the instrument's ``hash``: the first 16 hex digits of SHA-256 of the
canonical JSON of everything the participant reads. Changing any word of an
instrument changes its hash, so an answer always names the exact wording it
was given to.

This module is pure: no I/O, no clock, no randomness.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Final, Literal

from backend.vocabulary import PerceptionAnswer

DECLINED: Final = "declined"
#: The label of the ``DECLINED`` option of a declinable item.
DECLINED_LABEL: Final = "Prefer not to say"
#: Length of ``Instrument.hash`` in hex digits.
HASH_HEX_DIGITS: Final = 16

ItemKind = Literal["likert", "choice"]


class AnswerError(ValueError):
    """An answer set that does not fit its instrument (missing, unknown or bad values)."""


@dataclass(frozen=True, slots=True)
class Option:
    """One answer the participant can choose: the stored ``value`` and the shown ``label``."""

    value: str
    label: str

    def to_json(self) -> dict[str, str]:
        """The option as a plain dict."""
        return {"value": self.value, "label": self.label}


@dataclass(frozen=True, slots=True)
class Item:
    """One question of an instrument.

    A ``likert`` item's option values are consecutive integers written as
    strings ("1" … "5"); its score is the number, mirrored on the scale when
    ``reverse`` is set. A ``choice`` item has no score. A ``declinable`` item
    carries the ``DECLINED`` option (last), and only a declinable item may.
    """

    id: str
    text: str
    kind: ItemKind
    options: tuple[Option, ...]
    reverse: bool = False
    declinable: bool = False
    _values: tuple[str, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        values = tuple(o.value for o in self.options)
        object.__setattr__(self, "_values", values)
        if self.kind not in ("likert", "choice"):
            raise ValueError(f"item {self.id!r}: unknown kind {self.kind!r}")
        if len(values) < 2:
            raise ValueError(f"item {self.id!r}: needs at least two options")
        if len(set(values)) != len(values):
            raise ValueError(f"item {self.id!r}: duplicate option values {values}")
        if self.declinable != (DECLINED in values):
            raise ValueError(
                f"item {self.id!r}: declinable={self.declinable} but the options "
                f"{'lack' if self.declinable else 'include'} {DECLINED!r}"
            )
        if self.reverse and self.kind != "likert":
            raise ValueError(f"item {self.id!r}: only a Likert item can be reverse-coded")
        if self.kind == "likert":
            points = self.likert_points
            if not points or points != tuple(range(points[0], points[0] + len(points))):
                raise ValueError(
                    f"item {self.id!r}: Likert values must be consecutive integers, got {values}"
                )

    @property
    def values(self) -> tuple[str, ...]:
        """The allowed answer values, in display order."""
        return self._values

    @property
    def likert_points(self) -> tuple[int, ...]:
        """The numeric points of a Likert item's scale (without ``DECLINED``); empty otherwise."""
        if self.kind != "likert":
            return ()
        points: list[int] = []
        for value in self._values:
            if value == DECLINED:
                continue
            if not (value.isascii() and value.isdigit()):
                return ()
            points.append(int(value))
        return tuple(points)

    def to_json(self) -> dict[str, Any]:
        """The item as a plain dict (what the tablet shows, and what the hash covers)."""
        return {
            "id": self.id,
            "text": self.text,
            "kind": self.kind,
            "options": [o.to_json() for o in self.options],
            "reverse": self.reverse,
            "declinable": self.declinable,
        }


@dataclass(frozen=True, slots=True)
class Instrument:
    """A questionnaire shown as one tablet screen: a title, a prompt and its items."""

    id: str
    title: str
    prompt: str
    items: tuple[Item, ...]
    _hash: str = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        ids = [i.id for i in self.items]
        if not ids:
            raise ValueError(f"instrument {self.id!r}: has no items")
        if len(set(ids)) != len(ids):
            raise ValueError(f"instrument {self.id!r}: duplicate item ids {ids}")
        object.__setattr__(self, "_hash", content_hash(self.content()))

    def content(self) -> dict[str, Any]:
        """Everything the participant reads, as plain data (the input of ``hash``)."""
        return {
            "id": self.id,
            "title": self.title,
            "prompt": self.prompt,
            "items": [i.to_json() for i in self.items],
        }

    @property
    def hash(self) -> str:
        """First 16 hex digits of SHA-256 of the canonical JSON of ``content()``."""
        return self._hash

    def item(self, item_id: str) -> Item:
        """The item called ``item_id``; ``AnswerError`` if there is none."""
        for it in self.items:
            if it.id == item_id:
                return it
        known = ", ".join(i.id for i in self.items)
        raise AnswerError(f"{self.id}: unknown item {item_id!r} (items: {known})")

    def to_json(self) -> dict[str, Any]:
        """The instrument as a plain dict, with its ``hash``, for the tablet."""
        return {**self.content(), "hash": self.hash}


def canonical_json(data: object) -> str:
    """JSON with sorted keys, no whitespace and ASCII escapes: one text per value."""
    return json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def content_hash(data: object) -> str:
    """First 16 hex digits of SHA-256 of ``canonical_json(data)``."""
    digest = hashlib.sha256(canonical_json(data).encode("utf-8")).hexdigest()
    return digest[:HASH_HEX_DIGITS]


def _choice(
    item_id: str, text: str, options: tuple[tuple[str, str], ...], *, declinable: bool
) -> Item:
    opts = tuple(Option(str(v), lab) for v, lab in options)
    if declinable:
        opts = (*opts, Option(DECLINED, DECLINED_LABEL))
    return Item(item_id, text, "choice", opts, declinable=declinable)


AGREEMENT_5: Final[tuple[Option, ...]] = (
    Option("1", "Strongly disagree"),
    Option("2", "Disagree"),
    Option("3", "Neither agree nor disagree"),
    Option("4", "Agree"),
    Option("5", "Strongly agree"),
)

DEMOGRAPHICS: Final = Instrument(
    id="demographics",
    title="About you",
    prompt=(
        "Please answer the questions below. You may choose “Prefer not to say” for any of them."
    ),
    items=(
        _choice(
            "age_range",
            "What is your age?",
            (
                ("18-24", "18–24"),
                ("25-30", "25–30"),
                ("31-35", "31–35"),
                ("36-40", "36–40"),
                ("41-45", "41–45"),
                ("46-50", "46–50"),
                ("51-55", "51–55"),
                ("56-60", "56–60"),
                ("61-65", "61–65"),
                ("66-plus", "66 or older"),
            ),
            declinable=True,
        ),
        _choice(
            "gender",
            "What is your gender?",
            (
                ("woman", "Woman"),
                ("man", "Man"),
                ("non-binary", "Non-binary"),
                ("other", "Self-described/Other"),
            ),
            declinable=True,
        ),
        _choice(
            "race_ethnicity",
            "What is your race/ethnicity?",
            (
                ("asian", "Asian or Asian American"),
                ("black", "Black or African American"),
                ("white", "Caucasian or White"),
                ("hispanic", "Hispanic or Latino"),
                ("native-american", "Native American or Alaska Native"),
                ("pacific-islander", "Native Hawaiian or Pacific Islander"),
                ("multiple", "Two or more races/ethnicities"),
                ("other", "Other"),
            ),
            declinable=True,
        ),
    ),
)

PERCEPTION: Final = Instrument(
    id="perception",
    title="Assistance",
    prompt="Think about the two trials you just did.",
    items=(
        _choice(
            "more_assistance",
            "Which trial had more assistance?",
            (
                (PerceptionAnswer.FIRST, "The first trial"),
                (PerceptionAnswer.SECOND, "The second trial"),
                (PerceptionAnswer.EQUAL, "They were equal"),
            ),
            declinable=False,
        ),
    ),
)

SOA: Final = Instrument(
    id="soa",
    title="Your experience",
    prompt="About the second trial of this round:",
    items=(
        Item(
            "obey",
            "The robot arm moved just like I wanted to, as if it was obeying my will.",
            "likert",
            AGREEMENT_5,
        ),
        Item(
            "control",
            "I felt as if I was controlling the movement of the robot arm.",
            "likert",
            AGREEMENT_5,
        ),
        Item(
            "intended",
            "I felt as if the robot arm did NOT move in the way I intended.",
            "likert",
            AGREEMENT_5,
            reverse=True,
        ),
        Item(
            "movement",
            "I felt as if I was causing the movement I saw.",
            "likert",
            AGREEMENT_5,
        ),
    ),
)

INSTRUMENTS: Final[dict[str, Instrument]] = {i.id: i for i in (DEMOGRAPHICS, PERCEPTION, SOA)}


def _allowed(item: Item) -> str:
    return ", ".join(repr(v) for v in item.values)


def _normalise(instrument: Instrument, item: Item, raw: object) -> str:
    """One answer as its option value; ``AnswerError`` if it is not one of them."""
    value: str | None = None
    if isinstance(raw, str):
        value = raw
    elif isinstance(raw, int) and not isinstance(raw, bool) and item.kind == "likert":
        value = str(raw)
    if value is None or value not in item.values:
        raise AnswerError(
            f"{instrument.id}.{item.id}: {raw!r} is not an allowed answer "
            f"(allowed: {_allowed(item)})"
        )
    return value


def validate_answers(instrument: Instrument, answers: Mapping[str, object]) -> dict[str, str]:
    """Check a full answer set against ``instrument``; return it as ``{item_id: value}``.

    Every item must be answered with one of its option values (a string; a
    Likert value may also be an int, which is normalised to its string). Any
    missing item, unknown item or bad value raises ``AnswerError`` naming the
    item and what is allowed. The result lists the items in instrument order.
    """
    if not isinstance(answers, Mapping):
        raise AnswerError(
            f"{instrument.id}: answers must be a mapping of item id to value, "
            f"got {type(answers).__name__}"
        )
    known = {i.id for i in instrument.items}
    unknown = sorted(repr(k) for k in answers if k not in known)
    if unknown:
        raise AnswerError(
            f"{instrument.id}: unknown item(s) {', '.join(unknown)} "
            f"(items: {', '.join(i.id for i in instrument.items)})"
        )
    missing = [i for i in instrument.items if i.id not in answers]
    if missing:
        detail = "; ".join(f"{i.id} (allowed: {_allowed(i)})" for i in missing)
        raise AnswerError(f"{instrument.id}: unanswered item(s): {detail}")
    return {i.id: _normalise(instrument, i, answers[i.id]) for i in instrument.items}


def score(instrument: Instrument, item_id: str, raw: str) -> float | None:
    """The numeric score of one stored answer, or ``None`` if it has none.

    A Likert answer scores its number; a reverse-coded item is mirrored on its
    scale (6 − raw on 1…5). A choice item, or a declined answer, scores ``None``.
    An unknown item or a value the item does not offer raises ``AnswerError``.
    """
    item = instrument.item(item_id)
    value = _normalise(instrument, item, raw)
    if item.kind != "likert" or value == DECLINED:
        return None
    points = item.likert_points
    number = int(value)
    if item.reverse:
        number = points[0] + points[-1] - number
    return float(number)
