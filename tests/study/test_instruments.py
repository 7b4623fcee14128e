"""The questionnaires: their content, hashes, validation and scoring."""

from __future__ import annotations

import dataclasses
import json
import re

import pytest
from hypothesis import given
from hypothesis import strategies as st

from backend.study.instruments import (
    DECLINED,
    INSTRUMENTS,
    AnswerError,
    Instrument,
    Item,
    Option,
    score,
    validate_answers,
)

DEMOGRAPHICS = INSTRUMENTS["demographics"]
PERCEPTION = INSTRUMENTS["perception"]
SOA = INSTRUMENTS["soa"]
LIKERT_ITEMS = [(i.id, i.reverse) for i in SOA.items]


def _values(instrument: Instrument, item_id: str) -> list[str]:
    return list(instrument.item(item_id).values)


def _labels(instrument: Instrument, item_id: str) -> list[str]:
    return [o.label for o in instrument.item(item_id).options]


@st.composite
def full_answers(draw: st.DrawFn, instrument: Instrument) -> dict[str, str]:
    return {i.id: draw(st.sampled_from(i.values)) for i in instrument.items}


instrument_ids = st.sampled_from(sorted(INSTRUMENTS))


# --- content ----------------------------------------------------------------


def test_exactly_three_instruments() -> None:
    assert set(INSTRUMENTS) == {"demographics", "perception", "soa"}
    for key, instrument in INSTRUMENTS.items():
        assert instrument.id == key


def test_demographics_categories_as_reported() -> None:
    assert DEMOGRAPHICS.title == "About you"
    assert [i.id for i in DEMOGRAPHICS.items] == ["age_range", "gender", "race_ethnicity"]
    assert _labels(DEMOGRAPHICS, "age_range") == [
        "18–24", "25–30", "31–35", "36–40", "41–45", "46–50", "51–55", "56–60", "61–65",
        "66 or older", "Prefer not to say",
    ]  # fmt: skip
    assert _labels(DEMOGRAPHICS, "gender") == [
        "Woman", "Man", "Non-binary", "Self-described/Other", "Prefer not to say",
    ]  # fmt: skip
    assert _labels(DEMOGRAPHICS, "race_ethnicity") == [
        "Asian or Asian American",
        "Black or African American",
        "Caucasian or White",
        "Hispanic or Latino",
        "Native American or Alaska Native",
        "Native Hawaiian or Pacific Islander",
        "Two or more races/ethnicities",
        "Other",
        "Prefer not to say",
    ]
    assert _values(DEMOGRAPHICS, "age_range")[0] == "18-24"
    assert _values(DEMOGRAPHICS, "gender")[0] == "woman"
    assert _values(DEMOGRAPHICS, "race_ethnicity")[0] == "asian"


def test_every_demographics_item_is_declinable() -> None:
    for item in DEMOGRAPHICS.items:
        assert item.kind == "choice"
        assert item.declinable
        assert Option(DECLINED, "Prefer not to say") in item.options
        assert validate_answers(DEMOGRAPHICS, {i.id: DECLINED for i in DEMOGRAPHICS.items})


def test_only_demographics_is_declinable() -> None:
    for instrument in (PERCEPTION, SOA):
        for item in instrument.items:
            assert not item.declinable
            assert DECLINED not in item.values
    with pytest.raises(AnswerError, match="more_assistance"):
        validate_answers(PERCEPTION, {"more_assistance": DECLINED})


def test_option_values_are_short_ascii_slugs() -> None:
    for instrument in INSTRUMENTS.values():
        for item in instrument.items:
            for value in item.values:
                assert re.fullmatch(r"[a-z0-9][a-z0-9-]{0,23}", value), (item.id, value)


def test_perception_question() -> None:
    (item,) = PERCEPTION.items
    assert item.id == "more_assistance"
    assert item.text == "Which trial had more assistance?"
    assert item.kind == "choice"
    assert list(item.options) == [
        Option("first", "The first trial"),
        Option("second", "The second trial"),
        Option("equal", "They were equal"),
    ]


def test_soa_is_table_one() -> None:
    assert SOA.prompt == "About the second trial of this round:"
    assert [(i.id, i.text, i.reverse) for i in SOA.items] == [
        ("obey", "The robot arm moved just like I wanted to, as if it was obeying my will.", False),
        ("control", "I felt as if I was controlling the movement of the robot arm.", False),
        ("intended", "I felt as if the robot arm did NOT move in the way I intended.", True),
        ("movement", "I felt as if I was causing the movement I saw.", False),
    ]
    for item in SOA.items:
        assert item.kind == "likert"
        assert list(item.options) == [
            Option("1", "Strongly disagree"),
            Option("2", "Disagree"),
            Option("3", "Neither agree nor disagree"),
            Option("4", "Agree"),
            Option("5", "Strongly agree"),
        ]


def test_to_json_is_plain_and_has_the_hash() -> None:
    for instrument in INSTRUMENTS.values():
        data = instrument.to_json()
        assert json.loads(json.dumps(data)) == data
        assert data["hash"] == instrument.hash
        assert data["id"] == instrument.id
        assert set(data) == {"id", "title", "prompt", "items", "hash"}
        for item in data["items"]:
            assert set(item) == {"id", "text", "kind", "options", "reverse", "declinable"}
            for option in item["options"]:
                assert set(option) == {"value", "label"}


def test_malformed_items_are_refused() -> None:
    two = (Option("a", "A"), Option("b", "B"))
    with pytest.raises(ValueError, match="declinable"):
        Item("x", "X?", "choice", two, declinable=True)
    with pytest.raises(ValueError, match="declinable"):
        Item("x", "X?", "choice", (*two, Option(DECLINED, "No")))
    with pytest.raises(ValueError, match="duplicate"):
        Item("x", "X?", "choice", (Option("a", "A"), Option("a", "B")))
    with pytest.raises(ValueError, match="reverse"):
        Item("x", "X?", "choice", two, reverse=True)
    with pytest.raises(ValueError, match="consecutive"):
        Item("x", "X?", "likert", two)
    with pytest.raises(ValueError, match="duplicate item"):
        Instrument("i", "T", "P", (Item("x", "X?", "choice", two),) * 2)


# --- hashes -----------------------------------------------------------------


def test_hashes_are_16_hex_digits_and_distinct() -> None:
    hashes = [i.hash for i in INSTRUMENTS.values()]
    for h in hashes:
        assert re.fullmatch(r"[0-9a-f]{16}", h)
    assert len(set(hashes)) == 3


@given(instrument_ids)
def test_same_content_same_hash(instrument_id: str) -> None:
    original = INSTRUMENTS[instrument_id]
    copy = Instrument(
        original.id,
        original.title,
        original.prompt,
        tuple(
            Item(i.id, i.text, i.kind, tuple(Option(o.value, o.label) for o in i.options),
                 reverse=i.reverse, declinable=i.declinable)
            for i in original.items
        ),
    )  # fmt: skip
    assert copy == original
    assert copy.hash == original.hash


@given(instrument_ids, st.data(), st.text(min_size=1, max_size=20))
def test_any_text_change_changes_the_hash(
    instrument_id: str, data: st.DataObject, extra: str
) -> None:
    original = INSTRUMENTS[instrument_id]
    where = data.draw(st.sampled_from(["title", "prompt", "item", "option"]))
    changed: Instrument
    if where in ("title", "prompt"):
        changed = dataclasses.replace(original, **{where: getattr(original, where) + extra})
    else:
        k = data.draw(st.integers(0, len(original.items) - 1))
        item = original.items[k]
        if where == "item":
            new_item = dataclasses.replace(item, text=item.text + extra)
        else:
            j = data.draw(st.integers(0, len(item.options) - 1))
            options = list(item.options)
            options[j] = Option(options[j].value, options[j].label + extra)
            new_item = dataclasses.replace(item, options=tuple(options))
        items = list(original.items)
        items[k] = new_item
        changed = dataclasses.replace(original, items=tuple(items))
    assert changed.hash != original.hash


def test_reverse_flag_changes_the_hash() -> None:
    items = list(SOA.items)
    items[0] = dataclasses.replace(items[0], reverse=True)
    assert dataclasses.replace(SOA, items=tuple(items)).hash != SOA.hash


# --- validation ---------------------------------------------------------------


@given(instrument_ids, st.data())
def test_any_full_answer_set_is_accepted(instrument_id: str, data: st.DataObject) -> None:
    instrument = INSTRUMENTS[instrument_id]
    answers = data.draw(full_answers(instrument))
    assert validate_answers(instrument, answers) == answers


@given(st.lists(st.integers(1, 5), min_size=4, max_size=4))
def test_likert_ints_are_normalised_to_strings(points: list[int]) -> None:
    answers = dict(zip([i.id for i in SOA.items], points, strict=True))
    assert validate_answers(SOA, answers) == {k: str(v) for k, v in answers.items()}


@given(instrument_ids, st.data())
def test_missing_item_is_refused(instrument_id: str, data: st.DataObject) -> None:
    instrument = INSTRUMENTS[instrument_id]
    answers = data.draw(full_answers(instrument))
    gone = data.draw(st.sampled_from(sorted(answers)))
    del answers[gone]
    with pytest.raises(AnswerError, match=re.escape(gone)):
        validate_answers(instrument, answers)


@given(instrument_ids, st.data(), st.text(min_size=1, max_size=12))
def test_unknown_item_is_refused(instrument_id: str, data: st.DataObject, name: str) -> None:
    instrument = INSTRUMENTS[instrument_id]
    answers: dict[str, object] = dict(data.draw(full_answers(instrument)))
    if name in answers:
        name += "_x"
    answers[name] = "1"
    with pytest.raises(AnswerError, match="unknown item"):
        validate_answers(instrument, answers)


@given(instrument_ids, st.data(), st.text(max_size=12))
def test_bad_value_is_refused(instrument_id: str, data: st.DataObject, bad: str) -> None:
    instrument = INSTRUMENTS[instrument_id]
    answers: dict[str, object] = dict(data.draw(full_answers(instrument)))
    item = data.draw(st.sampled_from(instrument.items))
    if bad in item.values:
        bad += "?"
    answers[item.id] = bad
    with pytest.raises(AnswerError) as caught:
        validate_answers(instrument, answers)
    message = str(caught.value)
    assert item.id in message
    for value in item.values:
        assert repr(value) in message  # names the allowed values


junk = st.one_of(
    st.none(),
    st.booleans(),
    st.floats(allow_nan=True),
    st.lists(st.text(max_size=3), max_size=2),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
    st.binary(max_size=4),
    st.integers(),
)


@given(instrument_ids, st.data(), junk)
def test_non_string_junk_is_refused(instrument_id: str, data: st.DataObject, bad: object) -> None:
    instrument = INSTRUMENTS[instrument_id]
    answers: dict[str, object] = dict(data.draw(full_answers(instrument)))
    item = data.draw(st.sampled_from(instrument.items))
    if item.kind == "likert" and type(bad) is int and 1 <= bad <= 5:
        bad = bad + 10  # an in-range int is a valid Likert answer
    answers[item.id] = bad
    with pytest.raises(AnswerError, match=re.escape(item.id)):
        validate_answers(instrument, answers)


def test_ints_are_not_accepted_for_choice_items() -> None:
    with pytest.raises(AnswerError, match="more_assistance"):
        validate_answers(PERCEPTION, {"more_assistance": 1})


@pytest.mark.parametrize("answers", [None, "obey=1", ["obey"], 5])
def test_answers_must_be_a_mapping(answers: object) -> None:
    with pytest.raises(AnswerError, match="mapping"):
        validate_answers(SOA, answers)  # type: ignore[arg-type]


# --- scoring ----------------------------------------------------------------


@given(st.integers(1, 5))
def test_reverse_coded_item(raw: int) -> None:
    assert score(SOA, "intended", str(raw)) == 6 - raw


@given(st.sampled_from([i for i, reverse in LIKERT_ITEMS if not reverse]), st.integers(1, 5))
def test_non_reverse_items_score_their_value(item_id: str, raw: int) -> None:
    assert score(SOA, item_id, str(raw)) == float(raw)


@given(st.sampled_from([i for i, _ in LIKERT_ITEMS]), st.sampled_from(["1", "2", "3", "4", "5"]))
def test_every_likert_score_is_on_the_scale(item_id: str, raw: str) -> None:
    value = score(SOA, item_id, raw)
    assert isinstance(value, float)
    assert 1.0 <= value <= 5.0


@given(st.sampled_from([PERCEPTION, DEMOGRAPHICS]), st.data())
def test_choice_and_declined_answers_have_no_score(
    instrument: Instrument, data: st.DataObject
) -> None:
    item = data.draw(st.sampled_from(instrument.items))
    raw = data.draw(st.sampled_from(item.values))
    assert score(instrument, item.id, raw) is None


def test_declined_likert_has_no_score() -> None:
    points = tuple(Option(str(n), str(n)) for n in range(1, 6))
    item = Item("x", "X?", "likert", (*points, Option(DECLINED, "No")), declinable=True)
    instrument = Instrument("t", "T", "P", (item,))
    assert score(instrument, "x", DECLINED) is None
    assert score(instrument, "x", "2") == 2.0


def test_score_refuses_unknown_items_and_values() -> None:
    with pytest.raises(AnswerError, match="unknown item"):
        score(SOA, "nope", "3")
    with pytest.raises(AnswerError, match="obey"):
        score(SOA, "obey", "6")
    with pytest.raises(AnswerError, match="obey"):
        score(SOA, "obey", DECLINED)
