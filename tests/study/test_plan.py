"""The paper's protocol as drawn from a seed, pinned rule by rule over many seeds."""

from __future__ import annotations

from collections import Counter
from functools import cache

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.study.plan import (
    ALPHA_LEVELS,
    CONDITIONS,
    DELTAS,
    DIAL_START,
    GENERATOR,
    MAX_SEED,
    PHASES,
    PLAN_VERSION,
    ROUNDS,
    Plan,
    PlanError,
    Step,
    _Draws,
    check_seed,
    draw_perception_rounds,
    draw_plan,
    load_plan,
)

seeds = st.integers(0, MAX_SEED)
many = settings(max_examples=300)

EXPERIMENTAL_TASKS = ("cylinder", "golf_ball")
TELEOP_OBJECTS = ("pringles", "holder", "tomato_paste", "cylinder", "golf_ball")
REPEATABLE = ("pringles", "holder", "tomato_paste")


def trials(plan: Plan, phase: str) -> list[Step]:
    return [s for s in plan.steps if s.phase == phase and s.kind == "trial"]


def valid_signs(alpha_second: float, delta: float) -> set[int]:
    """The signs that keep ``alpha_second + sign * delta`` in [0, 1] (``{0}`` for delta 0)."""
    if delta == 0:
        return {0}
    return {s for s in (+1, -1) if -1e-9 <= alpha_second + s * delta <= 1 + 1e-9}


# --- structure -------------------------------------------------------------------------


@many
@given(seeds)
def test_phases_come_in_protocol_order_each_opened_by_its_instructions(seed: int):
    plan = draw_plan(seed)
    assert (plan.generator, plan.plan_version, plan.seed) == (GENERATOR, PLAN_VERSION, seed)
    phases = [s.phase for s in plan.steps]
    order = list(dict.fromkeys(phases))
    assert order == list(PHASES)
    # Each phase is one contiguous block.
    assert phases == sorted(phases, key=order.index)
    for phase in PHASES:
        first = next(s for s in plan.steps if s.phase == phase)
        assert first.kind == "instruction"
        assert first.script
    demographics = [s for s in plan.steps if s.phase == "demographics"]
    assert [s.kind for s in demographics] == ["instruction", "survey"]
    assert demographics[1].instruments == ("demographics",)


@many
@given(seeds)
def test_step_ids_are_unique_and_indices_count_from_zero(seed: int):
    plan = draw_plan(seed)
    assert [s.index for s in plan.steps] == list(range(len(plan.steps)))
    ids = [s.id for s in plan.steps]
    assert len(set(ids)) == len(ids)
    for s in plan.steps:
        assert plan.step(s.id) is s
        assert s.id.startswith(f"{s.phase}/")
    with pytest.raises(KeyError):
        plan.step("no/such/step")


@many
@given(seeds)
def test_trial_and_survey_fields_are_set_where_they_belong(seed: int):
    for s in draw_plan(seed).steps:
        if s.kind == "trial":
            assert s.task is not None and s.goal is not None and s.placement
            assert s.alpha_mode in ("fixed", "dial")
            assert s.alpha is not None and 0.0 <= s.alpha <= 1.0
            assert s.instruments == () and s.about_step is None
        else:
            assert s.task is None and s.goal is None and s.alpha_mode is None
            assert s.alpha is None and s.pair_position is None
            assert not s.repeatable and not s.data_collection
        if s.kind == "survey":
            assert s.instruments
        else:
            assert s.instruments == ()


# --- teleoperation and assistive system training ---------------------------------------


@many
@given(seeds)
def test_teleop_training_is_the_five_objects_in_order_alone_the_first_three_repeatable(
    seed: int,
):
    plan = draw_plan(seed)
    teleop = trials(plan, "teleop_training")
    assert tuple(s.task for s in teleop) == TELEOP_OBJECTS
    assert tuple(s.task for s in teleop if s.repeatable) == REPEATABLE
    for s in teleop:
        assert (s.alpha_mode, s.alpha, s.show_alpha) == ("fixed", 0.0, False)
        assert not s.data_collection
    assert [s.goal for s in teleop[3:]] == ["near", "near"]
    # Nothing else in the plan may be repeated.
    assert all(not s.repeatable for s in plan.steps if s.phase != "teleop_training")


@many
@given(seeds)
def test_assist_training_is_each_task_at_one_pose_then_each_at_the_other_dial_from_half(
    seed: int,
):
    plan = draw_plan(seed)
    intro = next(s for s in plan.steps if s.phase == "assist_training")
    assert intro.kind == "instruction"
    assert intro.script is not None
    assert "alpha" in intro.script and "diagram" in intro.script.lower()
    assist = trials(plan, "assist_training")
    assert len(assist) == 4
    for s in assist:
        assert (s.alpha_mode, s.alpha, s.show_alpha) == ("dial", DIAL_START, True)
        assert not s.data_collection
    first, second = assist[:2], assist[2:]
    assert sorted(s.task for s in first) == sorted(EXPERIMENTAL_TASKS)
    assert [s.task for s in second] == [s.task for s in first]
    assert len({s.goal for s in first}) == 1
    assert len({s.goal for s in second}) == 1
    assert {first[0].goal, second[0].goal} == {"near", "far"}
    # "Each experimental task again": first at the pose of the teleoperation training.
    teleop_goals = {s.task: s.goal for s in trials(plan, "teleop_training")}
    assert all(s.goal == teleop_goals[s.task] for s in first)


# --- assistance perception test --------------------------------------------------------


@many
@given(seeds)
def test_perception_rounds_draw_alphas_and_deltas_without_repetition(seed: int):
    plan = draw_plan(seed)
    rounds = plan.perception_rounds
    assert [r.round for r in rounds] == list(range(1, ROUNDS + 1)) == [1, 2, 3, 4, 5]
    assert sorted(r.alpha_second for r in rounds) == sorted(ALPHA_LEVELS)
    assert sorted(r.delta for r in rounds) == sorted(DELTAS)
    for r in rounds:
        assert abs(abs(r.alpha_first - r.alpha_second) - r.delta) < 1e-9
        assert 0.0 <= r.alpha_first <= 1.0
        assert abs(r.alpha_first - (r.alpha_second + r.sign * r.delta)) < 1e-9
        signs = valid_signs(r.alpha_second, r.delta)
        assert r.sign in signs
        if len(signs) == 1:
            (only,) = signs
            assert r.sign == only
        expected = (
            "first"
            if r.alpha_first > r.alpha_second
            else "second"
            if r.alpha_first < r.alpha_second
            else "equal"
        )
        assert r.correct_answer == expected
        assert (r.correct_answer == "equal") == (r.delta == 0)


@many
@given(seeds)
def test_perception_steps_are_pairs_of_hidden_fixed_trials_each_followed_by_a_survey(seed: int):
    plan = draw_plan(seed)
    steps = [s for s in plan.steps if s.phase == "perception"]
    assert steps[0].kind == "instruction"
    body = steps[1:]
    assert [s.kind for s in body] == ["trial", "trial", "survey"] * ROUNDS
    perception_trials = [s for s in body if s.kind == "trial"]
    assert len(perception_trials) == 10
    for r, (t1, t2, survey) in zip(
        plan.perception_rounds, (body[i : i + 3] for i in range(0, len(body), 3)), strict=True
    ):
        for position, trial, alpha in ((1, t1, r.alpha_first), (2, t2, r.alpha_second)):
            assert trial.task == "tomato_paste"
            assert (trial.alpha_mode, trial.show_alpha) == ("fixed", False)
            assert trial.alpha == alpha
            assert (trial.round, trial.pair_position, trial.delta) == (r.round, position, r.delta)
            assert not trial.data_collection
        assert survey.instruments == ("perception", "soa")
        assert survey.about_step == t2.id
        assert survey.round == r.round
    # The dial is off throughout the test.
    assert all(s.alpha_mode != "dial" for s in perception_trials)


#: Seeds for the statistical tests: fixed, so the counts below are deterministic.
STAT_SEEDS = range(2000)


@cache
def stat_plans() -> tuple[Plan, ...]:
    """The plans of ``STAT_SEEDS``, drawn once for all the statistical tests."""
    return tuple(draw_plan(seed) for seed in STAT_SEEDS)


def test_the_sign_is_drawn_among_the_valid_ones_both_occurring_when_both_are_valid():
    counts: Counter[tuple[float, float, int]] = Counter()
    for plan in stat_plans():
        for r in plan.perception_rounds:
            counts[(r.alpha_second, r.delta, r.sign)] += 1
    for a2 in ALPHA_LEVELS:
        for d in DELTAS:
            signs = valid_signs(a2, d)
            seen = {s for (x, y, s), n in counts.items() if (x, y) == (a2, d) and n}
            assert seen <= signs
            total = sum(counts[(a2, d, s)] for s in signs)
            # Every (alpha, delta) pairing occurs (expected 2000 * 5 / 25 = 400 times).
            assert 300 <= total <= 500, (a2, d, total)
            if len(signs) == 2:
                plus = counts[(a2, d, +1)]
                assert 0.35 * total <= plus <= 0.65 * total, (a2, d, plus, total)


def test_draw_perception_rounds_signs_are_uniform_among_the_valid_ones():
    plus = minus = 0
    for seed in STAT_SEEDS:
        for r in draw_perception_rounds(_Draws(seed)):
            if len(valid_signs(r.alpha_second, r.delta)) == 2:
                plus += r.sign == +1
                minus += r.sign == -1
    # Two-sign pairings: alpha 0.5 with 4 deltas, 0.25 and 0.75 with 2 each: 8 of 25.
    n = plus + minus
    assert 0.25 * len(STAT_SEEDS) * 5 <= n <= 0.4 * len(STAT_SEEDS) * 5
    assert abs(plus - n / 2) <= 4 * (n**0.5) / 2  # within 4 standard deviations


def test_alpha_second_and_delta_orders_are_uniform_ish():
    firsts = Counter(p.perception_rounds[0].alpha_second for p in stat_plans())
    deltas = Counter(p.perception_rounds[0].delta for p in stat_plans())
    assert set(firsts) == set(ALPHA_LEVELS)
    assert set(deltas) == set(DELTAS)
    assert all(300 <= n <= 500 for n in firsts.values()), firsts
    assert all(300 <= n <= 500 for n in deltas.values()), deltas


# --- final training and preference study -----------------------------------------------


@many
@given(seeds)
def test_final_training_is_a_permutation_of_the_four_conditions_dial_from_half(seed: int):
    plan = draw_plan(seed)
    final = [(c.task, c.goal) for c in plan.final_training]
    assert sorted(final) == sorted(CONDITIONS)
    assert len(set(final)) == 4
    steps = trials(plan, "final_training")
    assert [(s.task, s.goal) for s in steps] == final
    for s in steps:
        assert (s.alpha_mode, s.alpha, s.show_alpha) == ("dial", DIAL_START, True)
        assert not s.data_collection


@many
@given(seeds)
def test_preference_is_eight_recorded_trials_each_condition_twice_dial_from_half(seed: int):
    plan = draw_plan(seed)
    preference = [(c.task, c.goal) for c in plan.preference_trials]
    assert len(preference) == 8
    assert Counter(preference) == dict.fromkeys(CONDITIONS, 2)
    steps = trials(plan, "preference")
    assert [(s.task, s.goal) for s in steps] == preference
    for s in steps:
        assert (s.alpha_mode, s.alpha, s.show_alpha) == ("dial", DIAL_START, True)
    # Recorded trials are the preference study's, and only those.
    assert [s for s in plan.steps if s.data_collection] == steps


@many
@given(seeds)
def test_every_dial_trial_starts_at_one_half_and_shows_alpha(seed: int):
    plan = draw_plan(seed)
    dial = [s for s in plan.steps if s.alpha_mode == "dial"]
    assert len(dial) == 4 + 4 + 8
    assert all(s.alpha == DIAL_START == 0.5 and s.show_alpha for s in dial)
    assert {s.phase for s in dial} == {"assist_training", "final_training", "preference"}


def test_orders_vary_across_seeds():
    final = Counter(p.final_training for p in stat_plans())
    preference = Counter(p.preference_trials[0] for p in stat_plans())
    assert len(final) == 24  # every order of the four conditions occurs
    assert all(40 <= n <= 130 for n in final.values()), final  # expected 83 each
    assert all(400 <= n <= 600 for n in preference.values()), preference  # expected 500


# --- a pure function of the seed -------------------------------------------------------


@many
@given(seeds)
def test_a_plan_is_a_pure_function_of_its_seed(seed: int):
    plan = draw_plan(seed)
    assert draw_plan(seed) == plan
    assert draw_plan(seed).to_json_dict() == plan.to_json_dict()
    assert load_plan(plan.to_json_dict()) == plan


def test_different_seeds_usually_give_different_plans():
    drawn = [draw_plan(seed) for seed in range(200)]
    keys = {(p.perception_rounds, p.final_training, p.preference_trials) for p in drawn}
    assert len(keys) >= 198


@pytest.mark.parametrize(
    "bad", [-1, MAX_SEED + 1, 2**64, True, False, 1.0, 3.5, "3", None, float("nan")]
)
def test_seeds_outside_the_range_or_not_ints_are_refused(bad: object):
    with pytest.raises(PlanError, match="seed"):
        draw_plan(bad)  # type: ignore[arg-type]
    with pytest.raises(PlanError):
        check_seed(bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("good", [0, 1, MAX_SEED])
def test_seeds_at_the_ends_of_the_range_are_accepted(good: int):
    assert check_seed(good) == good
    assert draw_plan(good).seed == good


def test_load_plan_refuses_what_is_not_a_plan():
    data = draw_plan(0).to_json_dict()
    with pytest.raises(PlanError):
        load_plan({})
    with pytest.raises(PlanError):
        load_plan({**data, "surprise": 1})
    with pytest.raises(PlanError):
        load_plan({**data, "steps": [{**data["steps"][0], "phase": "nap"}]})


# --- golden values: what a seed produces may change only with PLAN_VERSION ---------------

GOLDEN: dict[int, dict[str, list[tuple]]] = {
    0: {
        "rounds": [
            (1, 0.2, 0.5, 0.3, -1),
            (2, 0.85, 0.75, 0.1, +1),
            (3, 0.0, 0.0, 0.0, 0),
            (4, 0.65, 0.25, 0.4, +1),
            (5, 0.8, 1.0, 0.2, -1),
        ],
        "final": [
            ("golf_ball", "near"),
            ("golf_ball", "far"),
            ("cylinder", "near"),
            ("cylinder", "far"),
        ],
        "preference": [
            ("cylinder", "far"),
            ("golf_ball", "near"),
            ("cylinder", "near"),
            ("golf_ball", "far"),
            ("cylinder", "near"),
            ("cylinder", "far"),
            ("golf_ball", "far"),
            ("golf_ball", "near"),
        ],
    },
    12345: {
        "rounds": [
            (1, 0.55, 0.25, 0.3, +1),
            (2, 0.4, 0.0, 0.4, +1),
            (3, 0.6, 0.5, 0.1, +1),
            (4, 0.55, 0.75, 0.2, -1),
            (5, 1.0, 1.0, 0.0, 0),
        ],
        "final": [
            ("cylinder", "far"),
            ("golf_ball", "near"),
            ("golf_ball", "far"),
            ("cylinder", "near"),
        ],
        "preference": [
            ("cylinder", "far"),
            ("golf_ball", "far"),
            ("cylinder", "far"),
            ("golf_ball", "near"),
            ("cylinder", "near"),
            ("golf_ball", "near"),
            ("golf_ball", "far"),
            ("cylinder", "near"),
        ],
    },
}


@pytest.mark.parametrize("seed", sorted(GOLDEN))
def test_golden_plans(seed: int):
    """A change here changes what participants get: it needs a new PLAN_VERSION."""
    assert (GENERATOR, PLAN_VERSION) == ("soalab.paper_protocol", 1)
    plan = draw_plan(seed)
    golden = GOLDEN[seed]
    assert [
        (r.round, r.alpha_first, r.alpha_second, r.delta, r.sign) for r in plan.perception_rounds
    ] == golden["rounds"]
    assert [(c.task, c.goal) for c in plan.final_training] == golden["final"]
    assert [(c.task, c.goal) for c in plan.preference_trials] == golden["preference"]
    assert len(plan.steps) == 43


# --- the agency cap as a protocol option --------------------------------------------------


def test_the_agency_cap_option_caps_the_final_training_and_preference_trials_only():
    import math  # noqa: PLC0415

    from backend.study.plan import PlanOptions  # noqa: PLC0415

    theta = math.radians(30)
    options = PlanOptions(preference_alpha_cap="agency_cap", preference_theta_max_rad=theta)
    capped, paper = draw_plan(7, options), draw_plan(7)
    # the same draws: only the condition differs
    assert capped.preference_trials == paper.preference_trials
    assert [s.id for s in capped.steps] == [s.id for s in paper.steps]
    for step in capped.steps:
        if step.kind == "trial" and step.phase in ("final_training", "preference"):
            assert (step.alpha_cap, step.theta_max_rad) == ("agency_cap", theta)
        else:
            assert (step.alpha_cap, step.theta_max_rad) == ("none", None)
    assert all(s.alpha_cap == "none" for s in paper.steps)
    assert load_plan(capped.to_json_dict()) == capped


def test_a_plan_stored_before_the_options_existed_still_loads_as_the_papers():
    data = draw_plan(3).to_json_dict()
    del data["options"]
    for step in data["steps"]:
        del step["alpha_cap"], step["theta_max_rad"], step["goal_source"], step["goal_candidates"]
    assert load_plan(data) == draw_plan(3)


def test_an_agency_cap_without_theta_max_is_refused():
    from backend.study.plan import PlanOptions  # noqa: PLC0415

    with pytest.raises(ValueError, match="theta_max"):
        PlanOptions(preference_alpha_cap="agency_cap")
    with pytest.raises(ValueError, match="theta_max"):
        PlanOptions(preference_theta_max_rad=0.5)


# --- goal inference as a protocol option --------------------------------------------------


def test_the_goal_inference_option_infers_the_goal_in_final_training_and_preference_only():
    from backend.study.plan import PlanOptions  # noqa: PLC0415

    inferred = draw_plan(7, PlanOptions(preference_goal_inference=True))
    paper = draw_plan(7)
    assert inferred.preference_trials == paper.preference_trials
    assert [s.id for s in inferred.steps] == [s.id for s in paper.steps]
    for step in inferred.steps:
        if step.kind == "trial" and step.phase in ("final_training", "preference"):
            other = "golf_ball" if step.task == "cylinder" else "cylinder"
            assert step.goal_source == "inferred"
            assert step.goal_candidates == (f"{step.task}/{step.goal}", f"{other}/{step.goal}")
            assert "goal inference" in (step.placement or "")
        else:
            assert (step.goal_source, step.goal_candidates) == ("known", ())
    assert load_plan(inferred.to_json_dict()) == inferred


def test_goal_inference_and_the_agency_cap_combine():
    import math  # noqa: PLC0415

    from backend.study.plan import PlanOptions  # noqa: PLC0415

    options = PlanOptions(
        preference_alpha_cap="agency_cap",
        preference_theta_max_rad=math.radians(20),
        preference_goal_inference=True,
    )
    step = draw_plan(2, options).step("preference/1")
    assert (step.alpha_cap, step.goal_source) == ("agency_cap", "inferred")
