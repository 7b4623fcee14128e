"""The scripted participant presses again when its grasp press never reached the arm."""

from __future__ import annotations

from backend.control.loop import ControlLoop, SimulatedClock
from backend.inputs.scripted import ScriptedParticipant
from backend.robots.twin import TwinRobot
from backend.storage.recorder import MemoryRecorder
from sim.tasks import goal_position


class StallAtPressClock(SimulatedClock):
    """Simulated time that jumps ``stall_s`` once, the first time the participant presses.

    This is what a loop thread held off for longer than the press looks like (at a
    high rehearsal speed a tenth of a second of loop time is a few wall milliseconds):
    the whole press falls between two ticks and the arm never sees it.
    """

    def __init__(self, participant: ScriptedParticipant, stall_s: float) -> None:
        super().__init__()
        self.participant = participant
        self.stall_s = stall_s
        self.stalled = False

    def sleep_until(self, deadline: float) -> None:
        self.participant.read(deadline)  # its own 60 Hz updates, up to the deadline
        if not self.stalled and self.participant.pressed_grasp:
            self.stalled = True
            deadline += self.stall_s
        super().sleep_until(deadline)


def test_a_lost_grasp_press_is_pressed_again(twin_robot: TwinRobot):
    task, goal = "cylinder", "near"
    twin_robot.reset(task, goal)
    p_goal = goal_position(task, goal)
    participant = ScriptedParticipant(p_goal, seed=3)
    participant.perceive(0.0, twin_robot.read_state().p_tcp)
    clock = StallAtPressClock(participant, stall_s=0.5)
    recorder = MemoryRecorder()
    loop = ControlLoop(
        twin_robot,
        participant,
        recorder,
        p_goal,
        clock=clock,
        on_tick=lambda s: participant.perceive(s.t, s.p_tcp, s.grasp_phase),
    )
    loop.run(duration_s=40.0, until=lambda s: s.grasp_phase in ("succeeded", "failed"))
    assert clock.stalled, "the participant never pressed"
    phases = [s.grasp_phase for s in recorder.samples]
    assert phases[-1] in ("succeeded", "failed"), "the trial stalled after a lost press"
    assert participant.grasp_retries >= 1
    # The first press fell into the stall: no recorded tick saw the button before the retry.
    first_press = next(i for i, s in enumerate(recorder.samples) if s.grasp_button)
    assert recorder.samples[first_press].t >= participant.profile.retry_after_s
