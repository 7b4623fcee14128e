"""The simulated participant: its profile file, its judgement, its answers, its dial."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from backend.cli import main
from backend.inputs.scripted import DialPolicy, ParticipantProfile, ScriptedParticipant
from backend.simulation.participant import SimulatedParticipant, agreement, p_notice
from backend.simulation.profile import (
    ProfileError,
    SimulationProfile,
    load_profile,
    parse_profile,
    profile_toml,
)
from backend.study.instruments import DEMOGRAPHICS, PERCEPTION, SOA, validate_answers
from backend.study.plan import draw_plan


def test_printed_profile_reads_back_as_the_defaults(tmp_path: Path) -> None:
    path = tmp_path / "profile.toml"
    path.write_text(profile_toml(SimulationProfile()))
    assert load_profile(path) == SimulationProfile()


def test_print_profile_prints_the_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "cohort", "--print-profile"]) == 0
    assert parse_profile(tomllib.loads(capsys.readouterr().out)) == SimulationProfile()


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("[perception]\nlapse_rate = 1.5\n", "perception.lapse_rate"),
        ("[soa.intended]\nslope_alpha = 'steep'\n", "soa.intended.slope_alpha"),
        ("[dial]\npreferred_alpha_weights = [1.0]\n", "dial"),
        ("[joystick]\nreaction_delay = 0.2\n", "joystick.reaction_delay"),
        ("[soa]\ncut_points = [1.5, 1.0, 3.5, 4.5]\n", "soa"),
    ],
)
def test_a_bad_value_is_refused_naming_its_field(tmp_path: Path, text: str, field: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ProfileError, match=rf"{path}: {field}"):
        load_profile(path)


def test_the_cli_refuses_a_bad_profile_with_the_field(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[dial]\nbefore_start_share = -0.1\n")
    assert main(["simulate", "cohort", "--profile", str(path), "--print-profile"]) == 2
    assert "dial.before_start_share" in capsys.readouterr().err


@given(
    st.floats(0.0, 1.0),
    st.floats(0.0, 1.0),
    st.floats(0.02, 0.5),
    st.floats(0.5, 5.0),
    st.floats(0.0, 0.5),
)
def test_noticing_grows_with_the_difference_and_is_bounded_by_lapses(
    d1: float, d2: float, jnd: float, slope: float, lapse: float
) -> None:
    lo, hi = sorted((d1, d2))
    assert 0.0 <= p_notice(lo, jnd, slope, lapse) <= p_notice(hi, jnd, slope, lapse) <= 1 - lapse
    assert p_notice(0.0, jnd, slope, lapse) == 0.0
    assert p_notice(jnd, jnd, slope, lapse) == pytest.approx(0.5 * (1 - lapse))


@given(st.floats(-10, 10), st.floats(-10, 10))
def test_agreement_is_a_monotone_cut_into_one_to_five(a: float, b: float) -> None:
    cuts = SimulationProfile().soa.cut_points
    lo, hi = sorted((a, b))
    assert 1 <= agreement(lo, cuts) <= agreement(hi, cuts) <= 5


def test_answers_fit_the_instruments_and_depend_only_on_the_seed() -> None:
    plan = draw_plan(7)
    a, b = SimulatedParticipant(7), SimulatedParticipant(7)
    for r in plan.perception_rounds:
        assert a.perception_answer(r) == b.perception_answer(r)
        validate_answers(PERCEPTION, {"more_assistance": a.perception_answer(r)})
        soa = a.soa_answers(r.round, r.alpha_second, 0.1)
        assert soa == b.soa_answers(r.round, r.alpha_second, 0.1)
        assert validate_answers(SOA, soa) == soa
    assert validate_answers(DEMOGRAPHICS, a.demographics()) == b.demographics()
    others = {SimulatedParticipant(s).traits for s in range(20)}
    assert len(others) == 20  # people differ


def test_soa_falls_with_alpha_and_intended_is_given_before_reverse_coding() -> None:
    people = [SimulatedParticipant(s) for s in range(200)]
    low = [p.soa_answers(1, 0.0, 0.0) for p in people]
    high = [p.soa_answers(1, 1.0, 0.0) for p in people]
    for item in ("obey", "control", "movement"):
        assert np.mean([int(x[item]) for x in low]) > np.mean([int(x[item]) for x in high]) + 1
    # Intended is worded negatively: people agree with it more when alpha is high.
    assert (
        np.mean([int(x["intended"]) for x in high]) > np.mean([int(x["intended"]) for x in low]) + 1
    )


def test_perception_is_mostly_equal_at_a_small_delta_and_right_at_a_large_one() -> None:
    rounds = {r.delta: r for s in range(40) for r in draw_plan(s).perception_rounds}
    people = [SimulatedParticipant(s) for s in range(300)]
    small = [p.perception_answer(rounds[0.1]) for p in people]
    large = [p.perception_answer(rounds[0.4]) for p in people]
    assert small.count("equal") / len(small) > 0.5
    right = str(rounds[0.4].correct_answer)
    assert large.count(right) / len(large) > 0.75


def test_a_scheduled_dial_changes_at_its_offsets_from_the_start() -> None:
    dial = DialPolicy(mode="schedule", initial_alpha=0.5, schedule=((0.0, 1.0), (2.0, 0.75)))
    s = ScriptedParticipant(
        [0.5, 0.0, 0.2], seed=1, profile=ParticipantProfile(dial=dial), start_t=10.0
    )
    s.perceive(10.0, [0.4, 0.0, 0.3])
    first = s.read(10.0)
    assert first is not None and first.alpha == 1.0  # before the start: at its first input
    late = s.read(11.9)
    assert late is not None and late.alpha == 1.0
    after = s.read(12.05)
    assert after is not None and after.alpha == 0.75
    assert s.alpha_changes == 2


def test_a_bad_dial_schedule_is_refused() -> None:
    with pytest.raises(ValueError, match="in order"):
        DialPolicy(mode="schedule", schedule=((2.0, 0.5), (1.0, 0.5)))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        DialPolicy(mode="schedule", schedule=((0.0, 1.5),))


def test_the_dial_model_resembles_the_papers_preferences() -> None:
    """RQ5/RQ6 shares of the dial model on 7 s trials (the physics adds little to them)."""
    means, stds = [], []
    t = np.arange(0.0, 7.0, 0.002)
    for seed in range(600):
        person = SimulatedParticipant(seed)
        for i in range(8):
            alpha = np.full_like(t, 0.5)
            for offset, target in person.dial_schedule(f"preference/{i + 1}", 1, 0.5):
                alpha[t >= offset] = target
            means.append(alpha.mean())
            stds.append(alpha.std())
    m, s = np.asarray(means), np.asarray(stds)
    assert 0.45 <= np.mean(np.abs(m - 0.5) <= 0.05 + 1e-9) <= 0.65  # paper 53.6 %
    assert 0.12 <= np.mean(m >= 0.95 - 1e-9) <= 0.28  # paper 20.3 %
    assert 0.02 <= np.mean(m == 0.0) <= 0.09  # paper 4.7 %
    assert 0.58 <= np.mean(s == 0.0) <= 0.76  # paper 66.7 %
    assert 0.10 <= np.mean(s >= 0.1 - 1e-9) <= 0.22  # paper 15.6 %


def test_the_cohorts_json_line_has_the_issues_fields() -> None:
    from backend.simulation.cohort import CohortResult, participant_seed  # noqa: PLC0415

    result = CohortResult(
        participants=2, trials=62, simulated_s=500.0, wall_s=20.0, workers=2, completed=True
    )
    line = result.to_json()
    assert line == {
        "participants": 2,
        "trials": 62,
        "simulated_s": 500.0,
        "wall_s": 20.0,
        "realtime_factor": 25.0,
        "workers": 2,
    }
    assert result.simulated_s_per_cpu_s is None  # no worker reported its CPU time
    result.worker_cpu_s = [12.5, 7.5]
    assert result.simulated_s_per_cpu_s == 25.0  # 500 simulated s over 20 CPU s
    assert result.to_json() == line  # the issue's line keeps its fields
    assert [participant_seed(4, i) for i in range(3)] == [participant_seed(4, i) for i in range(3)]
    assert len({participant_seed(4, i) for i in range(50)}) == 50
