"""One simulated participant's whole session, through the study service a person goes through.

``SessionDriver`` plays the experimenter and the participant's tablet: it
starts the session (or picks up the one in progress), continues past every
instruction, starts every trial (the control service's rehearsal mode lets
the participant's stick drive it: ``TrialSticks`` makes it), confirms each
trial with the twin's verdict, re-runs a trial that was cut, and answers every
tablet screen through the tablet's own functions (``tablet_screen`` and
``submit_answers``: the instrument's hash, scoring and the refusal of
duplicates apply). It writes nothing to the tables itself.

``PacedClock`` is the simulated clock of a cohort: time jumps from tick to
tick while a trial runs (as fast as the machine computes), and between trials
ticks only when the study service hands the control thread work (arming the
next trial, starting it): an idle loop leaves the processor to the study
service's database work (the closing of a trial, the tablet's answers, the next
trial's set-up), and how long that work takes in wall time changes nothing in
the samples. The same seed gives the same trials, sample for sample.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from backend.control.loop import SimulatedClock
from backend.control.service import ControlService, TrialSpec
from backend.inputs.scripted import ScriptedParticipant
from backend.simulation.participant import SimulatedParticipant
from backend.study import runner
from backend.study.service import ConflictError, StudyService
from backend.vocabulary import AlphaMode
from sim.tasks import goal_position

log = logging.getLogger(__name__)

#: Where a simulated tablet says it was paired (never opened).
TABLET_BASE_URL = "http://simulated-tablet.invalid"
#: Wall seconds a trial may take before the session gives up on it (a stuck loop).
TRIAL_WALL_TIMEOUT_S = 600.0
#: The reason logged with the re-run of a trial that was cut.
RERUN_REASON = "simulated cohort: the trial was cut; run it again"


class SessionStuckError(RuntimeError):
    """A simulated session could not go on (a trial that never ended, a refusal)."""


class PacedClock(SimulatedClock):
    """Simulated time: jumps during a trial; between trials, one tick per piece of work.

    Between trials the loop has nothing to compute but the control service's
    intents (arm, start, stop, reset): ``sleep_until`` waits for the next one
    (the service calls ``wake`` with each, and at its shutdown), then jumps. The
    number of ticks between two trials, and with it the arm's state and the
    loop time at each start, is then the same in every run of the same seed;
    with the idle arm ticking at wall pace instead, it depended on how long the
    study's database work took. The wait has no timeout for the same reason: a
    tick after, say, half a second without work put one session of a loaded
    24-participant run one tick later in loop time than the same session of an
    unloaded run.
    """

    def __init__(self) -> None:
        super().__init__()
        #: Is a trial running now (set once the control service exists).
        self.busy: Callable[[], bool] = lambda: False
        self._work = threading.Event()

    def wake(self) -> None:
        """Work for the control thread (an intent) is queued: tick now (any thread)."""
        self._work.set()

    def sleep_until(self, deadline: float) -> None:
        """Jump to ``deadline``; between trials, first wait for work."""
        if not self.busy():
            self._work.wait()
            # Work queued after the wait returned runs at this tick too: the intents are
            # applied after this returns.
            self._work.clear()
        super().sleep_until(deadline)


@dataclass
class _NextTrial:
    participant: SimulatedParticipant
    step_id: str
    attempt: int


class TrialSticks:
    """The control service's ``scripted`` factory: the simulated participant's stick per trial."""

    def __init__(self, v_max_m_s: float) -> None:
        self.v_max_m_s = v_max_m_s
        self.next: _NextTrial | None = None

    def __call__(self, trial_id: int, spec: TrialSpec, start_t: float) -> ScriptedParticipant:
        """The stick of the trial the driver is starting (``next``)."""
        if self.next is None:
            raise RuntimeError(f"trial {trial_id} started without a simulated participant")
        n = self.next
        return n.participant.stick(
            n.step_id,
            n.attempt,
            goal_position(spec.task, spec.goal),
            start_t=start_t,
            v_max_m_s=self.v_max_m_s,
            dial_trial=spec.alpha_mode == AlphaMode.DIAL,
            initial_alpha=spec.alpha,
        )


@dataclass(frozen=True)
class TrialDone:
    """A trial of a simulated session ended: its id, status and duration (s of loop time)."""

    trial_id: int
    status: str
    duration_s: float


class SessionDriver:
    """Runs simulated sessions on one study service and its control service (one at a time)."""

    def __init__(
        self,
        study: StudyService,
        control: ControlService,
        sticks: TrialSticks,
        *,
        trial_duration: Callable[[int], float | None],
        trial_theta_d: Callable[[int], float | None],
    ) -> None:
        self.study = study
        self.control = control
        self.sticks = sticks
        self._trial_duration = trial_duration
        self._trial_theta_d = trial_theta_d
        self._ended = threading.Event()
        self._ended_trial: tuple[int, str] | None = None
        control.add_trial_end_listener(self._on_trial_end)

    def _on_trial_end(self, trial_id: int, status: str, grasp_success: bool | None) -> None:
        # Registered after the study service's listener: the session has moved on already.
        self._ended_trial = (trial_id, status)
        self._ended.set()

    def session_for(self, participant_id: int) -> int | None:
        """The participant's session to run: the active one, a new one, or None when done."""
        sessions = [s for s in self.study.sessions() if s["participant_id"] == participant_id]
        for s in sessions:
            if s["status"] == "active":
                return int(s["id"])
        if any(s["status"] == "completed" for s in sessions):
            return None
        return int(self.study.start_session(participant_id)["id"])

    def run(
        self,
        participant_id: int,
        participant: SimulatedParticipant,
        *,
        on_trial: Callable[[TrialDone], None] = lambda done: None,
        stop: threading.Event | None = None,
    ) -> bool:
        """Run the participant's session to its end; False when ``stop`` cut it first."""
        sid = self.session_for(participant_id)
        if sid is None:
            return True
        token = self.study.pair_tablet(sid, TABLET_BASE_URL).token
        while True:
            if stop is not None and stop.is_set():
                return False
            row = self.study.store.session(sid)
            assert row is not None
            state = row.state
            step = runner.current_step(row.plan, state)
            if step is None:
                return True
            if state.paused:
                self.study.apply(sid, "resume")
            elif state.stage == "awaiting_tablet":
                self._answer_screen(sid, token, participant)
            elif state.stage == "ready" and step.kind == "trial":
                done = self._run_trial(sid, participant, step.id, state.attempt, stop)
                if done is None:
                    return False
                on_trial(done)
            elif state.stage == "review":
                self.study.apply(sid, "confirm", success=bool(state.proposed_success))
            elif state.stage == "interrupted":
                self.study.apply(sid, "rerun", reason=RERUN_REASON)
            elif state.stage == "running":
                # A trial of this session runs (or ran) elsewhere: it is not ours to wait for.
                raise SessionStuckError(
                    f"session {sid} has trial {state.trial_id} running on another service"
                )
            else:  # an instruction, or a confirmed training trial: go on
                self.study.apply(sid, "continue")

    def _run_trial(
        self,
        sid: int,
        participant: SimulatedParticipant,
        step_id: str,
        attempt: int,
        stop: threading.Event | None,
    ) -> TrialDone | None:
        self.sticks.next = _NextTrial(participant, step_id, attempt)
        self._ended.clear()
        self._ended_trial = None
        self.study.apply(sid, "start_trial")
        row = self.study.store.session(sid)
        assert row is not None and row.state.trial_id is not None, sid
        trial_id = row.state.trial_id
        deadline = time.monotonic() + TRIAL_WALL_TIMEOUT_S
        while not self._ended.wait(0.05):
            if stop is not None and stop.is_set():
                # The trial may end by itself between the check and the stop: then the
                # session has moved on and there is nothing to stop.
                if self.control.current_trial_id == trial_id:
                    with contextlib.suppress(ConflictError):
                        self.study.apply(sid, "stop_trial")
                self._ended.wait(10.0)
                return None
            if time.monotonic() > deadline:
                raise SessionStuckError(f"trial {trial_id} of session {sid} did not end")
        ended = self._ended_trial
        assert ended is not None and ended[0] == trial_id, (ended, trial_id)
        duration = self._trial_duration(trial_id)
        return TrialDone(trial_id, ended[1], float(duration or 0.0))

    def _answer_screen(self, sid: int, token: str, participant: SimulatedParticipant) -> None:
        screen = self.study.tablet_screen(sid, token)
        if screen["state"] != "question":
            time.sleep(0.01)  # the survey's last answer is being stored
            return
        s = screen["screen"]
        instrument = s["instrument"]
        row = self.study.store.session(sid)
        assert row is not None
        step = row.plan.step(s["step_id"])
        answers: dict[str, object]
        if instrument["id"] == "demographics":
            answers = dict(participant.demographics())
        elif instrument["id"] == "perception":
            assert step.round is not None
            answers = {
                "more_assistance": participant.perception_answer(
                    row.plan.perception_rounds[step.round - 1]
                )
            }
        elif instrument["id"] == "soa":
            assert step.round is not None and step.about_step is not None
            rated = row.plan.step(step.about_step)
            trial_id = self.study.store.accepted_trial(sid, step.about_step)
            theta = None if trial_id is None else self._trial_theta_d(trial_id)
            assert rated.alpha is not None
            answers = dict(participant.soa_answers(step.round, rated.alpha, theta))
        else:  # pragma: no cover - the plan has no other instrument
            raise SessionStuckError(f"no simulated answers for instrument {instrument['id']!r}")
        self.study.submit_answers(sid, token, s["key"], instrument["hash"], answers)
