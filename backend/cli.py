"""The ``soalab`` command.

``soalab simulate``   one scripted trial on the MuJoCo twin, summarized
``soalab bench loop`` the 500 Hz real-time loop's timing
``soalab bench sim``  a scripted trial as fast as possible (real-time factor)

Human-readable figures go to stdout; with ``--json`` the last line of stdout
is one JSON object with the same figures. Errors are one line on stderr and
exit code 2.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Callable, Sequence
from typing import Any

from backend.bench import bench_loop, bench_sim, human_report
from backend.control.loop import LoopConfig, RealTimeClock
from backend.control.scripted_trial import run_scripted_trial
from backend.inputs.scripted import DialPolicy, ParticipantProfile
from backend.robots.twin import TwinRobot
from sim.errors import SimError
from sim.tasks import TASK_NAMES

log = logging.getLogger("soalab")


def _positive(kind: type[float] | type[int]) -> Callable[[str], float | int]:
    def parse(text: str) -> float | int:
        value = kind(text)
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
        return value

    return parse


def _emit(figures: dict[str, Any], title: str, as_json: bool) -> None:
    human_report(title, figures, print)
    if as_json:
        print(json.dumps(figures, allow_nan=True))


def _cmd_bench_loop(args: argparse.Namespace) -> int:
    print(f"running the {args.rate:g} Hz real-time loop for {args.seconds:g} s ...", flush=True)
    figures = bench_loop(seconds=args.seconds, rate_hz=args.rate, seed=args.seed)
    _emit(figures, "bench loop", args.json)
    return 0


def _cmd_bench_sim(args: argparse.Namespace) -> int:
    figures = bench_sim(task=args.task, goal=args.goal, seed=args.seed, alpha=args.alpha)
    _emit(figures, "bench sim", args.json)
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    robot = TwinRobot()
    robot.connect()
    try:
        config = LoopConfig(rate_hz=robot.control_rate_hz, alpha_fixed=args.alpha)
        profile = ParticipantProfile(dial=DialPolicy(mode="wander" if args.dial else "hold"))
        result = run_scripted_trial(
            robot,
            args.task,
            args.goal,
            seed=args.seed,
            config=config,
            profile=profile,
            clock=RealTimeClock() if args.realtime else None,
            timeout_s=args.timeout,
        )
    finally:
        robot.disconnect()
    samples = result.samples.samples
    thetas = [s.theta_d for s in samples if s.theta_d == s.theta_d]
    figures = {
        "task": args.task,
        "goal": args.goal,
        "seed": args.seed,
        "alpha": "dial" if args.alpha is None else args.alpha,
        "grasp_succeeded": result.grasp_succeeded,
        "duration_s": result.duration_s,
        "ticks": result.stats.ticks,
        "path_length_m": result.path_length_m,
        "mean_theta_d_rad": sum(thetas) / len(thetas) if thetas else float("nan"),
        "alpha_changes": result.participant.alpha_changes,
    }
    _emit(figures, "scripted trial", args.json)
    return 0


def _unit_interval(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"alpha must be in [0, 1], got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The command-line grammar."""
    parser = argparse.ArgumentParser(prog="soalab", description=__doc__.split("\n\n")[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    sub = parser.add_subparsers(dest="command", required=True)

    def trial_args(p: argparse.ArgumentParser, *, alpha_help: str) -> None:
        p.add_argument("--task", choices=TASK_NAMES, default="cylinder")
        p.add_argument("--goal", default="far", help="goal pose: near/far, or default")
        p.add_argument("--seed", type=int, default=0, help="scripted participant's seed")
        p.add_argument("--alpha", type=_unit_interval, default=None, help=alpha_help)
        p.add_argument("--json", action="store_true", help="last stdout line: one JSON object")

    sim = sub.add_parser("simulate", help="one scripted trial on the twin")
    trial_args(sim, alpha_help="fixed alpha in [0, 1]; default: the participant's dial")
    sim.add_argument("--dial", action="store_true", help="the participant turns the dial")
    sim.add_argument("--realtime", action="store_true", help="run at wall-clock speed")
    sim.add_argument("--timeout", type=_positive(float), default=60.0, help="seconds")
    sim.set_defaults(func=_cmd_simulate)

    bench = sub.add_parser("bench", help="benchmarks").add_subparsers(dest="bench", required=True)
    loop = bench.add_parser("loop", help="the real-time control loop on the twin")
    loop.add_argument("--seconds", type=_positive(float), default=60.0)
    loop.add_argument("--rate", type=_positive(float), default=500.0, help="Hz")
    loop.add_argument("--seed", type=int, default=0)
    loop.add_argument("--json", action="store_true", help="last stdout line: one JSON object")
    loop.set_defaults(func=_cmd_bench_loop)
    bsim = bench.add_parser("sim", help="one scripted trial as fast as possible")
    trial_args(bsim, alpha_help="fixed alpha; default: the dial")
    bsim.set_defaults(func=_cmd_bench_sim)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``soalab`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.func(args))
    except (SimError, ValueError) as exc:
        print(f"soalab: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("soalab: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
