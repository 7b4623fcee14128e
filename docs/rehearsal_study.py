"""Run whole rehearsal sessions on the twin, for the README's analysis figures.

Rehearsal data, not study results: each "participant" is the seeded scripted
participant driving the MuJoCo twin at rehearsal speed, and its tablet answers are
drawn at random (seeded) from each item's options. It goes through every step of
its plan as an experimenter would: continue past instructions, start each trial,
confirm the robot's proposed outcome, re-run an interrupted trial, answer every
tablet screen.

    MENAGERIE_ROOT=... uv run python docs/rehearsal_study.py --data-dir D --participants 3
    uv run soalab analyze --data-dir D --out REPORT
    uv run python docs/rehearsal_study.py --label REPORT/figures --out docs/img/analysis/rehearsal

The last line copies the report's RQ1-RQ3 figures with the label
"rehearsal data (scripted participants on the twin), not study results" drawn under each.
"""

from __future__ import annotations

import argparse
import random
import time
from pathlib import Path

from backend.control.loop import RealTimeClock
from backend.control.service import ControlService, wait_until
from backend.robots.twin import TwinRobot
from backend.storage.store import DatabaseTrialStore
from backend.study.instruments import INSTRUMENTS
from backend.study.service import StudyService
from backend.study.store import StudyStore

#: Wall seconds to wait for one trial at rehearsal speed on a loaded machine.
TRIAL_TIMEOUT_S = 180.0


def _answer_screens(study: StudyService, sid: int, rng: random.Random) -> None:
    """Answer every tablet screen of the current survey step (random options, seeded)."""
    token = study.pair_tablet(sid, "http://rehearsal.invalid").token
    while study.view(sid)["stage"] == "awaiting_tablet":
        screen = study.tablet_screen(sid, token)
        if screen["state"] != "question":
            time.sleep(0.05)
            continue
        s = screen["screen"]
        instrument = INSTRUMENTS[s["instrument"]["id"]]
        answers = {item.id: rng.choice(item.options).value for item in instrument.items}
        study.submit_answers(sid, token, s["key"], s["instrument"]["hash"], answers)


def run_session(study: StudyService, code: str, seed: int) -> None:
    """One participant's whole session, from enrolment to its last step."""
    rng = random.Random(seed)
    participant = study.enrol(code, seed)
    sid = int(study.start_session(participant["id"])["id"])
    while True:
        view = study.view(sid)
        stage, step = view["stage"], view["step"]
        if stage == "done":
            return
        if stage == "awaiting_tablet":
            _answer_screens(study, sid, rng)
        elif stage == "ready" and step["kind"] == "trial":
            study.act(sid, "start_trial")
            ok = wait_until(
                lambda: study.view(sid)["stage"] in ("review", "interrupted", "confirmed"),
                TRIAL_TIMEOUT_S,
                poll_s=0.05,
            )
            assert ok, f"{code}: trial of {step['id']} did not end"
        elif stage == "review":
            study.act(sid, "confirm", success=bool(view["proposed_success"]))
        elif stage == "interrupted":
            study.act(sid, "rerun", reason="rehearsal: re-run the cut trial")
        else:  # ready (instruction), confirmed (training): go on
            study.act(sid, "continue")
        print(f"{code}: step {view['step_number']}/{view['steps_total']} {stage}", flush=True)


#: What the README's rehearsal figures are, drawn under each.
LABEL = "rehearsal data (scripted participants on the twin), not study results"
#: The report's figures the README shows (the scripted participant never turns the dial,
#: so RQ5 and RQ6 would only show alpha = 0.5 throughout).
FIGURES = ("rq1_perception.png", "rq2_soa.png", "rq3_soa_path.png")


def label_figures(figures_dir: Path, out_dir: Path) -> None:
    """Copy ``FIGURES`` from a report to ``out_dir`` with ``LABEL`` drawn under each."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.image as mpimg  # noqa: PLC0415
    import matplotlib.pyplot as plt  # noqa: PLC0415

    out_dir.mkdir(parents=True, exist_ok=True)
    for name in FIGURES:
        img = mpimg.imread(figures_dir / name)
        h, w = img.shape[:2]
        dpi = 100
        strip = 36
        fig = plt.figure(figsize=(w / dpi, (h + strip) / dpi), dpi=dpi)
        ax = fig.add_axes((0, strip / (h + strip), 1, h / (h + strip)))
        ax.imshow(img)
        ax.axis("off")
        fig.text(0.5, strip / 2 / (h + strip), LABEL, ha="center", va="center", color="#b00020")
        fig.savefig(out_dir / name, dpi=dpi)
        plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--label", type=Path, default=None, help="a report's figures/ folder")
    parser.add_argument("--out", type=Path, default=None, help="where the labelled copies go")
    parser.add_argument("--data-dir", type=Path, default=None)
    parser.add_argument("--participants", type=int, default=3)
    parser.add_argument("--speed", type=float, default=8.0, help="rehearsal speed")
    parser.add_argument("--seed", type=int, default=1000)
    args = parser.parse_args()
    if args.label is not None:
        label_figures(args.label, args.out or Path("."))
        return
    if args.data_dir is None:
        parser.error("--data-dir is needed to run sessions")
    args.data_dir.mkdir(parents=True, exist_ok=True)
    store = DatabaseTrialStore.open(f"sqlite:///{args.data_dir / 'soalab.db'}")
    control = ControlService(
        TwinRobot(control_rate_hz=500.0),
        store,
        clock=RealTimeClock(speed=args.speed, spin_s=0.0),
        rehearsal=True,
    )
    study = StudyService(StudyStore(store.engine), control)
    control.start()
    try:
        for i in range(args.participants):
            run_session(study, f"R{i + 1:02d}", args.seed + i)
    finally:
        control.shutdown()
        store.close()


if __name__ == "__main__":
    main()
