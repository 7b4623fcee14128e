"""The study protocol as a declarative plan, drawn from a participant's seed.

``draw_plan(seed)`` returns the paper's protocol (see ``PHASES``) as an ordered
list of ``Step`` objects with every random choice made: the perception test's
alpha pairs and the order of the preference study's trials. A plan is a pure
function of ``(seed, PLAN_VERSION)``; it is stored whole at enrolment (with
``GENERATOR`` and ``PLAN_VERSION``), so neither a restart nor a new release
changes a plan already drawn.

Randomness comes from SHA-256 of ``"<generator>/<version>/<seed>/<n>"`` (the
n-th draw), not from ``random`` or numpy, whose streams may change between
releases: the same seed gives the same plan on every Python and every machine.
Any change to what a seed produces must bump ``PLAN_VERSION``.

The protocol (paper, "Study design"), with the choices the paper leaves open:

- ``demographics``: the tablet questionnaire, before anything else.
- ``teleop_training``: the Pringles can, the object holder and the small
  tomato-paste can (each repeatable), then the tall cylinder and the golf ball
  on its tee at their ``near`` pose. Alpha is fixed at 0 and not shown: the
  participant teleoperates alone.
- ``assist_training``: alpha explained (a script and the diagram); the dial on
  and starting at 0.5; each experimental task at ``near``, then at ``far``.
- ``perception``: five rounds of two trials with the tomato-paste can, alpha
  fixed and hidden, then the tablet asks the comparison question and the four
  sense-of-agency items about the round's second trial. The second alpha is
  drawn without repetition from ``ALPHA_LEVELS``, a delta without repetition
  from ``DELTAS``; the first alpha is the second plus or minus delta, the sign
  drawn among those that keep it in [0, 1] (no sign when delta is 0).
- ``final_training``: each experimental task at each goal pose, in random
  order (4 trials), dial on from 0.5.
- ``preference``: both tasks at both poses twice, in random order (8 recorded
  trials), dial on from 0.5.

Beyond the paper, ``PlanOptions`` lets a protocol run the final training and
the preference study under the agency cap (``alpha_cap = agency_cap`` with
``theta_max_rad``: the dial's alpha is lowered where it would turn the arm more
than theta_max away from the joystick), and under goal inference
(``goal_source = inferred``: both experimental objects stand on the table at
the trial's pose, the trial's own and the other one, and the robot infers
which the participant heads for instead of being told). The random draws do
not depend on the options: the same seed gives the same order under any of them.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from typing import Any, Final, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field

from backend.vocabulary import AlphaCap, AlphaMode, GoalSource, PerceptionAnswer, StudyPhase

GENERATOR: Final = "soalab.paper_protocol"
PLAN_VERSION: Final = 1

ALPHA_LEVELS: Final[tuple[float, ...]] = (0.0, 0.25, 0.5, 0.75, 1.0)
DELTAS: Final[tuple[float, ...]] = (0.0, 0.1, 0.2, 0.3, 0.4)
ROUNDS: Final = 5
#: Where the dial starts in every dial trial (paper: 0.5).
DIAL_START: Final = 0.5
#: The conditions of the final training and the preference study.
CONDITIONS: Final[tuple[tuple[str, str], ...]] = (
    ("cylinder", "near"),
    ("cylinder", "far"),
    ("golf_ball", "near"),
    ("golf_ball", "far"),
)
#: The experimental objects, in the conditions' order (goal inference's candidates).
EXPERIMENTAL_OBJECTS: Final[tuple[str, ...]] = tuple(dict.fromkeys(t for t, _ in CONDITIONS))
#: Phases in protocol order, with the title the panel shows.
PHASES: Final[dict[StudyPhase, str]] = {
    StudyPhase.DEMOGRAPHICS: "Demographics",
    StudyPhase.TELEOP_TRAINING: "Teleoperation training",
    StudyPhase.ASSIST_TRAINING: "Assistive system training",
    StudyPhase.PERCEPTION: "Assistance perception test",
    StudyPhase.FINAL_TRAINING: "Final training",
    StudyPhase.PREFERENCE: "Assistance preference study",
}
assert tuple(PHASES) == tuple(StudyPhase)

Phase = StudyPhase
StepKind = Literal["instruction", "trial", "survey"]


class Step(BaseModel):
    """One step of a plan: something to read aloud, a trial to run, or a tablet survey.

    ``id`` is unique in the plan and stable (it names the step in the
    database, the events and the export), e.g. ``perception/round-2/trial-1``.
    Trial fields are set for trial steps only, survey fields for surveys only.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    index: int = Field(ge=0, description="position in the plan, from 0")
    id: str
    phase: Phase
    kind: StepKind
    title: str = Field(description="what the panel shows as the step's heading")
    script: str | None = Field(None, description="text for the experimenter to read aloud")
    placement: str | None = Field(None, description="what to put where before the trial")
    # Trial steps.
    task: str | None = None
    goal: str | None = None
    alpha_mode: AlphaMode | None = None
    alpha: float | None = Field(None, description="the fixed alpha, or where the dial starts")
    show_alpha: bool = Field(True, description="is alpha shown on the participant's display")
    repeatable: bool = Field(False, description="the experimenter may repeat this trial")
    data_collection: bool = Field(False, description="a recorded trial of the preference study")
    round: int | None = Field(None, description="perception round, 1-5")
    pair_position: int | None = Field(None, description="1 or 2: first or second trial of a round")
    delta: float | None = Field(None, description="perception round's |alpha_1 - alpha_2|")
    alpha_cap: AlphaCap = Field(AlphaCap.NONE, description="what may lower the requested alpha")
    theta_max_rad: float | None = Field(None, description="the agency cap's bound (rad)")
    goal_source: GoalSource = Field(
        GoalSource.KNOWN, description="known: the robot is told the goal; inferred: it infers it"
    )
    goal_candidates: tuple[str, ...] = Field(
        (), description="goal inference's candidates (task/goal), the trial's own first"
    )
    # Survey steps.
    instruments: tuple[str, ...] = Field(
        (), description="instrument ids, one screen each, in order"
    )
    about_step: str | None = Field(None, description="the trial step a survey asks about")


class PerceptionRound(BaseModel):
    """One round of the assistance perception test."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    round: int = Field(ge=1, le=ROUNDS)
    alpha_first: float
    alpha_second: float
    delta: float
    #: +1 when alpha_first = alpha_second + delta, -1 when minus, 0 when delta is 0.
    sign: int

    @property
    def correct_answer(self) -> PerceptionAnswer:
        """``first``, ``second`` or ``equal``: which trial had more assistance."""
        if self.alpha_first > self.alpha_second:
            return PerceptionAnswer.FIRST
        if self.alpha_first < self.alpha_second:
            return PerceptionAnswer.SECOND
        return PerceptionAnswer.EQUAL


class Condition(BaseModel):
    """A task at a goal pose (final training and preference study)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    task: str
    goal: str


class PlanOptions(BaseModel):
    """A protocol's choices beyond the paper (the default is the paper's protocol)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    #: The final training and the preference study under the agency cap, or not.
    preference_alpha_cap: AlphaCap = AlphaCap.NONE
    #: The agency cap's theta_max (rad, in (0, pi]); set exactly when the cap is.
    preference_theta_max_rad: float | None = Field(None, gt=0.0, le=math.pi)
    #: The final training and the preference study with the goal inferred, not told.
    preference_goal_inference: bool = False

    def model_post_init(self, context: Any, /) -> None:
        """The cap and its theta_max come together."""
        capped = self.preference_alpha_cap == AlphaCap.AGENCY_CAP
        if capped != (self.preference_theta_max_rad is not None):
            raise ValueError("the agency cap needs preference_theta_max_rad, and only it")


class Plan(BaseModel):
    """A participant's whole protocol; ``steps`` is what the runner walks."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    generator: str
    plan_version: int
    seed: int
    perception_rounds: tuple[PerceptionRound, ...]
    final_training: tuple[Condition, ...]
    preference_trials: tuple[Condition, ...]
    steps: tuple[Step, ...]
    options: PlanOptions = PlanOptions()

    def step(self, step_id: str) -> Step:
        """The step called ``step_id`` (KeyError if none)."""
        for s in self.steps:
            if s.id == step_id:
                return s
        raise KeyError(step_id)

    def to_json_dict(self) -> dict[str, Any]:
        """The plan as plain JSON (what is stored and what ``soalab plan --json`` prints)."""
        return self.model_dump(mode="json")


class PlanError(ValueError):
    """A seed or a stored plan that cannot be used; the message says why."""


T = TypeVar("T")

#: Largest seed (seeds are non-negative and fit JSON numbers exactly: < 2**53).
MAX_SEED: Final = 2**53 - 1


class _Draws:
    """Uniform integers from SHA-256 of a counter: the same on every platform and release."""

    def __init__(self, seed: int) -> None:
        self._prefix = f"{GENERATOR}/{PLAN_VERSION}/{seed}/".encode()
        self._n = 0

    def _next64(self) -> int:
        digest = hashlib.sha256(self._prefix + str(self._n).encode()).digest()
        self._n += 1
        return int.from_bytes(digest[:8], "big")

    def below(self, n: int) -> int:
        """A uniform integer in [0, n) (rejection sampling: no modulo bias)."""
        if n <= 0:
            raise ValueError("n must be positive")
        limit = (1 << 64) - ((1 << 64) % n)
        while True:
            x = self._next64()
            if x < limit:
                return x % n

    def shuffled(self, items: Sequence[T]) -> list[T]:
        """A uniformly random permutation of ``items`` (Fisher-Yates)."""
        out = list(items)
        for i in range(len(out) - 1, 0, -1):
            j = self.below(i + 1)
            out[i], out[j] = out[j], out[i]
        return out


def draw_perception_rounds(draws: _Draws) -> tuple[PerceptionRound, ...]:
    """The five rounds: second alphas and deltas without repetition, a valid sign each."""
    seconds = draws.shuffled(ALPHA_LEVELS)
    deltas = draws.shuffled(DELTAS)
    rounds = []
    for i, (a2, d) in enumerate(zip(seconds, deltas, strict=True), start=1):
        signs = [s for s in (+1, -1) if 0.0 <= round(a2 + s * d, 4) <= 1.0] if d > 0 else [0]
        sign = signs[draws.below(len(signs))]
        a1 = round(a2 + sign * d, 4)
        rounds.append(PerceptionRound(round=i, alpha_first=a1, alpha_second=a2, delta=d, sign=sign))
    return tuple(rounds)


def plan_perception_rounds(seed: int) -> tuple[PerceptionRound, ...]:
    """The perception rounds ``draw_plan(seed)`` holds, without drawing the rest of the plan."""
    return draw_perception_rounds(_Draws(check_seed(seed)))


def check_seed(seed: int) -> int:
    """``seed`` if it is an int in [0, MAX_SEED], else ``PlanError``."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise PlanError(f"a seed is an integer from 0 to {MAX_SEED}, got {seed!r}")
    return seed


def draw_plan(seed: int, options: PlanOptions | None = None) -> Plan:
    """The plan a participant with ``seed`` gets (a pure function of the seed and options)."""
    check_seed(seed)
    options = options or PlanOptions()
    draws = _Draws(seed)
    rounds = draw_perception_rounds(draws)
    final = tuple(Condition(task=t, goal=g) for t, g in draws.shuffled(CONDITIONS))
    preference = tuple(Condition(task=t, goal=g) for t, g in draws.shuffled(CONDITIONS * 2))
    steps = _Steps()
    _demographics(steps)
    _teleop_training(steps)
    _assist_training(steps)
    _perception(steps, rounds)
    _final_training(steps, final, options)
    _preference(steps, preference, options)
    return Plan(
        generator=GENERATOR,
        plan_version=PLAN_VERSION,
        seed=seed,
        perception_rounds=rounds,
        final_training=final,
        preference_trials=preference,
        steps=tuple(steps.items),
        options=options,
    )


def load_plan(data: dict[str, Any]) -> Plan:
    """A stored plan read back (validated); ``PlanError`` when it is not one."""
    try:
        return Plan.model_validate(data)
    except ValueError as exc:
        raise PlanError(f"not a valid stored plan: {exc}") from exc


# --- the protocol's text and steps --------------------------------------------------------

OBJECT_NAMES: Final[dict[str, str]] = {
    "pringles": "the Pringles can",
    "holder": "the object holder",
    "tomato_paste": "the small tomato-paste can",
    "cylinder": "the tall cylinder",
    "golf_ball": "the golf ball on its tee",
}
GOAL_NAMES: Final[dict[str, str]] = {
    "near": "the near pose (left mark)",
    "far": "the far pose (right mark)",
    "default": "its mark",
}

SCRIPTS: Final[dict[str, str]] = {
    "welcome": (
        "Thank you for taking part. Please answer the few questions on the tablet; "
        "you may decline any of them."
    ),
    "teleop_intro": (
        "This is a robot arm with a two-finger gripper. You move it with the joystick: "
        "push forward and back to move the gripper forward and back, left and right to move "
        "it left and right, and twist the stick to move it up and down. Bring the gripper to "
        "just in front of the object; when you are happy with its position, press the trigger. "
        "The arm then moves forward a little, closes its fingers and lifts the object."
    ),
    "assist_intro": (
        "From now on the robot helps you. It knows where the object is and computes its own "
        "command straight toward it. What the arm does is a blend of your command and the "
        "robot's: alpha is the fraction that comes from the robot. At 0 the arm does only what "
        "you command; at 1 it does only what the robot commands; at 0.5 it is half of each. "
        "[Show the diagram: your command and the robot's command as two arrows, and the arm's "
        "movement as the arrow between them, closer to the robot's arrow the higher alpha is.] "
        "You set alpha with this dial; the monitor shows it as a bar and a percentage. The dial "
        "starts at 0.5 in every trial, and you may turn it at any moment, also before you "
        "start moving."
    ),
    "perception_intro": (
        "Now you will do five rounds of two trials with the small can. The dial is off: the "
        "robot sets the assistance, and it is not shown. After each round the tablet asks which "
        "of the two trials had more assistance, and how you felt during the second trial."
    ),
    "final_training_intro": (
        "The dial is on again and starts at 0.5. These four trials are practice: use the "
        "assistance as you like."
    ),
    "preference_intro": (
        "These eight trials are recorded. The dial starts at 0.5; set the assistance you "
        "prefer, at any moment."
    ),
}


class _Steps:
    def __init__(self) -> None:
        self.items: list[Step] = []

    def add(self, **fields: Any) -> Step:
        step = Step(index=len(self.items), **fields)
        self.items.append(step)
        return step


def _placement(task: str, goal: str) -> str:
    return f"Place {OBJECT_NAMES[task]} at {GOAL_NAMES[goal]}; the arm goes to its start pose."


def _trial(
    steps: _Steps,
    step_id: str,
    phase: Phase,
    task: str,
    goal: str,
    *,
    alpha_mode: AlphaMode,
    alpha: float,
    show_alpha: bool,
    **extra: Any,
) -> Step:
    return steps.add(
        id=step_id,
        phase=phase,
        kind="trial",
        title=f"{PHASES[phase]}: {OBJECT_NAMES[task]}, {GOAL_NAMES[goal]}",
        placement=extra.pop("placement", None) or _placement(task, goal),
        task=task,
        goal=goal,
        alpha_mode=alpha_mode,
        alpha=alpha,
        show_alpha=show_alpha,
        **extra,
    )


def _demographics(steps: _Steps) -> None:
    steps.add(
        id="demographics/welcome",
        phase=StudyPhase.DEMOGRAPHICS,
        kind="instruction",
        title="Welcome; pair the tablet",
        script=SCRIPTS["welcome"],
    )
    steps.add(
        id="demographics/survey",
        phase=StudyPhase.DEMOGRAPHICS,
        kind="survey",
        title="Demographics questionnaire (tablet)",
        instruments=("demographics",),
    )


def _teleop_training(steps: _Steps) -> None:
    steps.add(
        id="teleop_training/intro",
        phase=StudyPhase.TELEOP_TRAINING,
        kind="instruction",
        title="Introduce the arm and the joystick",
        script=SCRIPTS["teleop_intro"],
    )
    for task in ("pringles", "holder", "tomato_paste"):
        _trial(
            steps,
            f"teleop_training/{task}",
            StudyPhase.TELEOP_TRAINING,
            task,
            "default",
            alpha_mode=AlphaMode.FIXED,
            alpha=0.0,
            show_alpha=False,
            repeatable=True,
        )
    for task in ("cylinder", "golf_ball"):
        _trial(
            steps,
            f"teleop_training/{task}",
            StudyPhase.TELEOP_TRAINING,
            task,
            "near",
            alpha_mode=AlphaMode.FIXED,
            alpha=0.0,
            show_alpha=False,
        )


def _assist_training(steps: _Steps) -> None:
    steps.add(
        id="assist_training/intro",
        phase=StudyPhase.ASSIST_TRAINING,
        kind="instruction",
        title="Explain alpha and the dial (show the diagram)",
        script=SCRIPTS["assist_intro"],
    )
    for goal in ("near", "far"):
        for task in ("cylinder", "golf_ball"):
            _trial(
                steps,
                f"assist_training/{task}-{goal}",
                StudyPhase.ASSIST_TRAINING,
                task,
                goal,
                alpha_mode=AlphaMode.DIAL,
                alpha=DIAL_START,
                show_alpha=True,
            )


def _perception(steps: _Steps, rounds: Sequence[PerceptionRound]) -> None:
    steps.add(
        id="perception/intro",
        phase=StudyPhase.PERCEPTION,
        kind="instruction",
        title="Introduce the perception test (dial off)",
        script=SCRIPTS["perception_intro"],
    )
    for r in rounds:
        for position, alpha in ((1, r.alpha_first), (2, r.alpha_second)):
            _trial(
                steps,
                f"perception/round-{r.round}/trial-{position}",
                StudyPhase.PERCEPTION,
                "tomato_paste",
                "default",
                alpha_mode=AlphaMode.FIXED,
                alpha=alpha,
                show_alpha=False,
                round=r.round,
                pair_position=position,
                delta=r.delta,
            )
        steps.add(
            id=f"perception/round-{r.round}/survey",
            phase=StudyPhase.PERCEPTION,
            kind="survey",
            title=f"Round {r.round}: comparison and sense of agency (tablet)",
            instruments=("perception", "soa"),
            about_step=f"perception/round-{r.round}/trial-2",
            round=r.round,
            delta=r.delta,
        )


def _assistance(options: PlanOptions, c: Condition) -> dict[str, Any]:
    """The assistance fields of a final training or preference trial of condition ``c``.

    Under goal inference the candidates are the trial's object at its pose and the other
    experimental object at the same pose (the two stand apart on the table).
    """
    fields: dict[str, Any] = {
        "alpha_cap": options.preference_alpha_cap,
        "theta_max_rad": options.preference_theta_max_rad,
    }
    if options.preference_goal_inference:
        others = [t for t in EXPERIMENTAL_OBJECTS if t != c.task]
        fields["goal_source"] = GoalSource.INFERRED
        fields["goal_candidates"] = (f"{c.task}/{c.goal}", *(f"{t}/{c.goal}" for t in others))
        fields["placement"] = _placement_inferred(c.task, c.goal, others)
    return fields


def _placement_inferred(task: str, goal: str, others: Sequence[str]) -> str:
    also = " and ".join(f"{OBJECT_NAMES[t]} at {GOAL_NAMES[goal]}" for t in others)
    return (
        f"Place {OBJECT_NAMES[task]} at {GOAL_NAMES[goal]}, and also {also} (goal inference: "
        "the robot is not told which one the participant goes for); the arm goes to its "
        "start pose."
    )


def _final_training(steps: _Steps, conditions: Sequence[Condition], options: PlanOptions) -> None:
    steps.add(
        id="final_training/intro",
        phase=StudyPhase.FINAL_TRAINING,
        kind="instruction",
        title="Introduce the final training (dial on)",
        script=SCRIPTS["final_training_intro"],
    )
    for i, c in enumerate(conditions, start=1):
        _trial(
            steps,
            f"final_training/{i}",
            StudyPhase.FINAL_TRAINING,
            c.task,
            c.goal,
            alpha_mode=AlphaMode.DIAL,
            alpha=DIAL_START,
            show_alpha=True,
            **_assistance(options, c),
        )


def _preference(steps: _Steps, conditions: Sequence[Condition], options: PlanOptions) -> None:
    steps.add(
        id="preference/intro",
        phase=StudyPhase.PREFERENCE,
        kind="instruction",
        title="Introduce the recorded trials",
        script=SCRIPTS["preference_intro"],
    )
    for i, c in enumerate(conditions, start=1):
        _trial(
            steps,
            f"preference/{i}",
            StudyPhase.PREFERENCE,
            c.task,
            c.goal,
            alpha_mode=AlphaMode.DIAL,
            alpha=DIAL_START,
            show_alpha=True,
            data_collection=True,
            **_assistance(options, c),
        )
