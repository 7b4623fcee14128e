"""The ``soalab`` command.

``soalab serve``      the study service: control loop, 3D views, panel, database
``soalab export``     every table as CSV with its codebook
``soalab analyze``    the paper's analyses RQ1-RQ6 of an export: report, figures, tables
``soalab replay``     recorded trials again in the 3D view (one, or a pair side by side)
``soalab simulate``   one scripted trial on the MuJoCo twin, summarized (= ``simulate trial``)
``soalab simulate cohort`` a whole study with simulated participants, into one database
``soalab simulate power``  study size: the power of each planned test per N (simulated)
``soalab plan``       the study plan a participant with a given seed gets
``soalab devices``    input devices on this computer: axes, buttons, live values (Linux)
``soalab bench loop`` the 500 Hz real-time loop's timing
``soalab bench sim``  a scripted trial as fast as possible (real-time factor)
``soalab bench limits`` the safety envelope against an adversarial input source
``soalab bench latency`` stick steps end to end, stage by stage, to the display's page
``soalab bench cohort-tick`` one simulated participant as a cohort worker runs it (per CPU s)

Human-readable figures go to stdout; with ``--json`` the last line of stdout
is one JSON object with the same figures. Errors are one line on stderr and
exit code 2.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from backend.robots.base import RobotError
from backend.study.plan import MAX_SEED, Plan, PlanError, check_seed, draw_plan
from sim.errors import SimError
from sim.tasks import TASK_NAMES

if TYPE_CHECKING:
    from backend.config import Settings

log = logging.getLogger("soalab")


def _positive(kind: type[float] | type[int]) -> Callable[[str], float | int]:
    def parse(text: str) -> float | int:
        value = kind(text)
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
        return value

    return parse


def _emit(figures: dict[str, Any], title: str, as_json: bool) -> None:
    from backend.bench import human_report  # noqa: PLC0415

    human_report(title, figures, print)
    if as_json:
        print(json.dumps(figures, allow_nan=True))


def _cmd_bench_loop(args: argparse.Namespace) -> int:
    from backend.bench import bench_loop  # noqa: PLC0415

    print(f"running the {args.rate:g} Hz real-time loop for {args.seconds:g} s ...", flush=True)
    figures = bench_loop(
        seconds=args.seconds,
        rate_hz=args.rate,
        seed=args.seed,
        cpu_wakeup_latency_us=args.cpu_wakeup_latency_us,
    )
    _emit(figures, "bench loop", args.json)
    return 0


def _cmd_bench_sim(args: argparse.Namespace) -> int:
    from backend.bench import bench_sim  # noqa: PLC0415

    figures = bench_sim(task=args.task, goal=args.goal, seed=args.seed, alpha=args.alpha)
    _emit(figures, "bench sim", args.json)
    return 0


def _cmd_bench_limits(args: argparse.Namespace) -> int:
    from backend.bench_limits import bench_limits  # noqa: PLC0415

    print(
        f"driving the loop and the twin with adversarial input: {args.ticks} ticks, "
        f"seed {args.seed}, {args.workers} worker(s) ...",
        flush=True,
    )
    figures = bench_limits(
        args.ticks,
        seed=args.seed,
        workers=args.workers,
        progress=lambda msg: print(msg, flush=True),
    )
    examples = figures.pop("examples")
    if figures["violations"]:
        print(f"VIOLATIONS: {figures['violations']} {figures['violations_by_kind']}")
        for e in examples:
            print(f"  {e}")
    _emit(figures, "bench limits", args.json)
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    from backend.control.loop import LoopConfig, RealTimeClock  # noqa: PLC0415
    from backend.control.scripted_trial import run_scripted_trial  # noqa: PLC0415
    from backend.inputs.scripted import DialPolicy, ParticipantProfile  # noqa: PLC0415
    from backend.robots.twin import TwinRobot  # noqa: PLC0415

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


def _cohort_url(data_dir: str) -> str:
    """The database of ``--data-dir``: a URL as given, or the SQLite file in that folder."""
    if "://" in data_dir:
        return data_dir
    path = Path(data_dir)
    path.mkdir(parents=True, exist_ok=True)
    return _settings(data_dir=path).resolved_database_url


def _load_profile(path: Path | None) -> Any:
    from backend.simulation.profile import SimulationProfile, load_profile  # noqa: PLC0415

    return SimulationProfile() if path is None else load_profile(path)


def _cmd_simulate_cohort(args: argparse.Namespace) -> int:
    from backend.simulation.profile import profile_toml  # noqa: PLC0415

    profile = _load_profile(args.profile)
    if args.print_profile:
        print(profile_toml(profile), end="")
        return 0
    if args.participants is None or args.data_dir is None:
        raise ValueError("simulate cohort needs --participants N and --data-dir D")
    from backend.simulation.cohort import (  # noqa: PLC0415
        PROGRESS_INTERVAL_S,
        PROGRESS_LOG_INTERVAL_S,
        run_cohort,
    )

    url = _cohort_url(args.data_dir)
    tty = sys.stderr.isatty()

    def progress(line: str) -> None:
        if tty:
            print(f"\r{line}\x1b[K", end="", file=sys.stderr, flush=True)
        else:
            print(line, file=sys.stderr, flush=True)

    result = run_cohort(
        url,
        args.participants,
        seed=args.seed,
        workers=args.workers,
        profile=profile,
        resume=args.resume,
        control_rate_hz=args.control_rate_hz,
        progress=progress,
        progress_interval_s=PROGRESS_INTERVAL_S if tty else PROGRESS_LOG_INTERVAL_S,
    )
    if tty:
        print(file=sys.stderr)
    figures = result.to_json()
    from backend.bench import human_report  # noqa: PLC0415

    human_report(
        "simulate cohort",
        {
            **figures,
            "worker_utilisation": [round(u, 3) for u in result.worker_utilisation],
            "worker_cpu_s": [round(c, 1) for c in result.worker_cpu_s],
            "simulated_s_per_cpu_s": None
            if result.simulated_s_per_cpu_s is None
            else round(result.simulated_s_per_cpu_s, 2),
            "physics_only_rtf_per_core": None
            if result.physics_only_rtf is None
            else round(result.physics_only_rtf, 2),
            "share_of_physics_only": None
            if result.share_of_physics_only is None
            else round(result.share_of_physics_only, 3),
            "load_average_1min": round(os.getloadavg()[0], 2),
            "completed": result.completed,
        },
        print,
    )
    if not result.completed:
        print("stopped before the end: continue with --resume", file=sys.stderr)
    if args.json:
        print(json.dumps(figures))
    return 0 if result.completed else 130


def _cmd_simulate_power(args: argparse.Namespace) -> int:
    from backend.simulation.power import power_report, run_power  # noqa: PLC0415

    profile = _load_profile(args.profile)
    sizes = _sizes(args.participants)
    result = run_power(
        sizes,
        replicates=args.replicates,
        profile=profile,
        seed=args.seed,
        bank_url=_cohort_url(args.data_dir),
        figure=args.figure,
        workers=args.workers,
        progress=_stderr,
    )
    power_report(result, print)
    if args.json:
        print(json.dumps(result))
    return 0


def _sizes(text: str) -> list[int]:
    try:
        sizes = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise ValueError(f"--participants takes sizes like 8,12,16, got {text!r}") from None
    if not sizes or any(n < 2 for n in sizes):
        raise ValueError(f"--participants takes sizes of at least 2, got {text!r}")
    return sizes


def _seed(text: str) -> int:
    """A participant's seed: an integer in [0, MAX_SEED] (argparse type)."""
    try:
        return check_seed(int(text))
    except (ValueError, PlanError):
        raise argparse.ArgumentTypeError(
            f"a seed is an integer from 0 to {MAX_SEED}, got {text!r}"
        ) from None


def _alpha_setting(alpha_mode: str | None, alpha: float | None, show_alpha: bool) -> str:
    """A trial's alpha as the plan listing shows it, e.g. ``dial from 0.5, shown``."""
    shown = "shown" if show_alpha else "hidden"
    if alpha_mode == "dial":
        return f"dial from {alpha:g}, {shown}"
    return f"fixed {alpha:g}, {shown}"


def plan_report(plan: Plan, emit: Callable[[str], None]) -> None:
    """Write ``plan`` for a person to read: header, perception rounds, orders, every step."""
    emit(f"plan: {plan.generator} version {plan.plan_version}, seed {plan.seed}")
    emit("")
    emit("perception rounds")
    emit(f"  {'round':>5}  {'α first':>8}  {'α second':>8}  {'Δ':>5}")
    for r in plan.perception_rounds:
        emit(f"  {r.round:>5}  {r.alpha_first:>8.2f}  {r.alpha_second:>8.2f}  {r.delta:>5.2f}")
    emit("")
    for label, conditions in (
        ("final training", plan.final_training),
        ("preference trials", plan.preference_trials),
    ):
        emit(f"{label}:")
        for i, c in enumerate(conditions, start=1):
            emit(f"  {i}. {c.task} {c.goal}")
    emit("")
    emit("steps")
    phase_width = max(len(s.phase) for s in plan.steps)
    kind_width = max(len(s.kind) for s in plan.steps)
    number_width = len(str(len(plan.steps) - 1))
    for s in plan.steps:
        line = f"  {s.index:>{number_width}}  {s.phase:<{phase_width}}  {s.kind:<{kind_width}}  "
        line += s.title
        if s.kind == "trial":
            line += f" [α {_alpha_setting(s.alpha_mode, s.alpha, s.show_alpha)}"
            if s.repeatable:
                line += ", repeatable"
            if s.data_collection:
                line += ", recorded"
            line += "]"
        emit(line)


def _cmd_plan(args: argparse.Namespace) -> int:
    plan = draw_plan(args.seed)
    if args.json:
        print(json.dumps(plan.to_json_dict()))
    else:
        plan_report(plan, print)
    return 0


# The web stack (FastAPI, uvicorn, viser, SQLAlchemy) is imported only by the commands
# that serve or read the database, so that `soalab simulate` and `soalab bench` start fast
# and need none of it.


def _settings(**flags: Any) -> Settings:
    """Settings from the environment (SOALAB_*), overridden by the flags given."""
    from pydantic import ValidationError  # noqa: PLC0415

    from backend.config import Settings  # noqa: PLC0415

    overrides = {k: v for k, v in flags.items() if v is not None}
    try:
        return Settings(**overrides)
    except ValidationError as exc:
        raise ValueError(f"invalid settings: {exc}") from exc


def _cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn  # noqa: PLC0415

    from backend.control.realtime import raise_service_priority  # noqa: PLC0415
    from backend.main import create_app, socket_options  # noqa: PLC0415

    settings = _settings(
        host=args.host,
        port=args.port,
        data_dir=args.data_dir,
        robot=args.robot,
        robot_address=args.robot_address,
        input=args.input,
        rehearsal=args.rehearsal or None,
        rehearsal_speed=args.rehearsal_speed,
        # A process of its own unless asked otherwise (flag, or SOALAB_CONTROL_PROCESS).
        control_process=False
        if args.control_in_process
        else (None if "SOALAB_CONTROL_PROCESS" in os.environ else True),
    )
    if settings.robot == "gen3":
        from backend.robots.gen3 import load_kortex_api  # noqa: PLC0415

        load_kortex_api()  # before anything starts: one clear message if it is missing
    if settings.input == "server":
        from backend.runtime import check_server_input  # noqa: PLC0415

        check_server_input()
    if settings.rehearsal:
        print(
            f"SoA Lab: REHEARSAL: a scripted participant drives every trial, "
            f"time runs {settings.rehearsal_speed:g}x real time",
            flush=True,
        )
    print(
        f"SoA Lab: experimenter panel on http://{settings.host}:{settings.port}/ "
        f"(robot {settings.robot}, input {settings.input}, "
        f"data in {settings.data_dir.resolve()})",
        flush=True,
    )
    logging.getLogger("backend").setLevel(logging.INFO)  # a service logs its life cycle
    # Before any thread starts, so that all of the service's threads inherit it.
    raise_service_priority()
    # uvicorn shuts down gracefully on SIGTERM, then restores the handler it found and
    # raises the signal again; this handler makes that last step a clean exit (status 0).
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(0))
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        **socket_options(settings),
        log_level="info" if args.verbose else "warning",
        timeout_graceful_shutdown=5,
    )
    return 0


def devices_report(listing: Any, emit: Callable[[str], None]) -> None:
    """Write a ``DeviceListing`` for a person: each device, its role, axes and buttons."""
    for d in listing.devices:
        role = d["role"] or "not used (keyboard, mouse or other)"
        emit(f"{d['path']}  {d['key']}  [{role}]")
        for a in d["axes"]:
            emit(
                f"    axis {a['code']:>2} {a['name']:<14} {a['value']:>6}  "
                f"(min {a['min']}, max {a['max']}, flat {a['flat']})"
            )
        if d["relative"]:
            emit(f"    relative: {', '.join(d['relative'])}")
        if d["buttons"]:
            held = [b["name"] for b in d["buttons"] if b["pressed"]]
            emit(
                f"    {len(d['buttons'])} buttons "
                f"(0 is {d['buttons'][0]['name']}); held: {', '.join(held) or 'none'}"
            )
    if listing.unreadable:
        emit(f"not readable by this user: {', '.join(listing.unreadable)}")
    if listing.problem:
        emit(f"no devices listed: {listing.problem}")


def _cmd_devices(args: argparse.Namespace) -> int:
    import time  # noqa: PLC0415

    from backend.runtime import check_server_input  # noqa: PLC0415

    check_server_input()
    from backend.inputs.server_devices import list_input_devices  # noqa: PLC0415

    while True:
        listing = list_input_devices(args.input_dir)
        if args.json:
            print(
                json.dumps(
                    {
                        "devices": listing.devices,
                        "unreadable": listing.unreadable,
                        "problem": listing.problem,
                    }
                )
            )
        else:
            devices_report(listing, print)
        if not args.watch:
            return 0 if listing.devices else 1
        time.sleep(args.watch)
        if not args.json:
            print()


def _cmd_export(args: argparse.Namespace) -> int:
    from backend.storage.store import DatabaseTrialStore  # noqa: PLC0415

    settings = _settings(data_dir=args.data_dir)
    store = DatabaseTrialStore.open(settings.resolved_database_url, writer=False)
    try:
        from backend.export import export_store  # noqa: PLC0415

        counts = export_store(
            store, args.out, progress=lambda msg: print(msg, flush=True), fmt=args.format
        )
    finally:
        store.close()
    for name, rows in counts.items():
        print(f"{args.out / name}: {rows} rows")
    return 0


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _default_report_dir(export: Path) -> Path:
    """``<export>-report`` beside the export folder or zip."""
    stem = export.name[: -len(".zip")] if export.name.endswith(".zip") else export.name
    return export.with_name(f"{stem}-report")


def _cmd_analyze(args: argparse.Namespace) -> int:
    from backend.analysis.run import analyze_export, analyze_store  # noqa: PLC0415

    if (args.export is None) == (args.data_dir is None):
        raise ValueError("give either --export DIR (or ZIP) or --data-dir D")
    if args.export is not None:
        out = args.out or _default_report_dir(args.export)
        results = analyze_export(args.export, out, progress=_stderr)
    else:
        from backend.storage.store import DatabaseTrialStore  # noqa: PLC0415

        settings = _settings(data_dir=args.data_dir)
        out = args.out or settings.data_dir / "analysis"
        store = DatabaseTrialStore.open(settings.resolved_database_url, writer=False)
        try:
            results = analyze_store(store, out, progress=_stderr, source=store.label)
        finally:
            store.close()
    print(f"report: {Path(out) / 'report.html'}")
    print(f"results: {Path(out) / 'results.json'}")
    if args.json:
        print(json.dumps(results, ensure_ascii=False, allow_nan=False))
    return 0


def load_replay(args: argparse.Namespace) -> list[Any]:
    """The trials ``soalab replay`` was asked for, read from the export or the database."""
    from backend.replay.recording import (  # noqa: PLC0415
        load_from_database,
        load_from_export,
    )

    if (args.export is None) == (args.data_dir is None):
        raise ValueError("give either --export DIR (or ZIP) or --data-dir D")
    if len(args.trial) > 2:
        raise ValueError(f"at most two trials side by side, got {len(args.trial)}")
    if args.export is not None:
        return [load_from_export(args.export, n) for n in args.trial]
    url = _settings(data_dir=args.data_dir).resolved_database_url
    return [load_from_database(url, n) for n in args.trial]


def _cmd_replay(args: argparse.Namespace) -> int:
    from backend.replay.view import ReplayView  # noqa: PLC0415

    recordings = load_replay(args)
    view = ReplayView(recordings, host=args.host, port=args.port)
    try:
        for rec in recordings:
            print(f"{rec.label()}: {len(rec)} samples, {rec.duration_s:.2f} s", flush=True)
        print(f"SoA Lab: replay on {view.url} (Ctrl-C to stop)", flush=True)
        if args.play:
            view.play()
        signal.signal(signal.SIGTERM, lambda signum, frame: view.stop())
        view.wait()
    finally:
        view.stop()
    return 0


def _cmd_bench_analyze(args: argparse.Namespace) -> int:
    from backend.analysis.bench import bench_analyze  # noqa: PLC0415

    figures = bench_analyze(
        participants=args.participants,
        repeat=args.repeat,
        keep=args.keep,
        progress=lambda msg: print(msg, flush=True),
    )
    _emit(figures, "bench analyze", args.json)
    return 0


def _cmd_bench_export(args: argparse.Namespace) -> int:
    from backend.export.bench import bench_export, bench_export_parquet  # noqa: PLC0415

    if args.format == "parquet":
        figures = bench_export_parquet(
            args.rows,
            db_path=args.db,
            workers=args.workers,
            repeat=args.repeat,
            progress=lambda msg: print(msg, flush=True),
        )
        _emit(figures, "bench export --format parquet", args.json)
        return 0
    figures = bench_export(
        args.rows,
        db_path=args.db,
        workers=args.workers,
        repeat=args.repeat,
        progress=lambda msg: print(msg, flush=True),
    )
    _emit(figures, "bench export", args.json)
    return 0


def _cmd_bench_writer(args: argparse.Namespace) -> int:
    from backend.storage.bench import bench_writer  # noqa: PLC0415

    figures = bench_writer(
        args.seconds, args.rate, url=args.url, progress=lambda msg: print(msg, flush=True)
    )
    _emit(figures, "bench writer", args.json)
    return 0


def _cmd_bench_cohort_tick(args: argparse.Namespace) -> int:
    from backend.simulation.bench import bench_cohort_tick  # noqa: PLC0415

    what = "all its trials" if args.trials is None else f"its first {args.trials} trial(s)"
    print(f"one simulated participant, {what}, in this process ...", flush=True)
    figures = bench_cohort_tick(trials=args.trials, seed=args.seed)
    _emit(figures, "bench cohort-tick", args.json)
    return 0


def _cmd_bench_serve(args: argparse.Namespace) -> int:
    from backend.bench_server import bench_serve, side_by_side  # noqa: PLC0415

    figures = bench_serve(
        args.seconds,
        progress=lambda msg: print(msg, flush=True),
        stress=args.stress,
        export_samples=args.export_samples,
        control_in_process=args.control_in_process,
    )
    if not args.stress:
        _emit(figures, "bench serve", args.json)
        return 0
    side_by_side(figures, print)
    if args.json:
        print(json.dumps(figures, allow_nan=True))
    return 0


def _cmd_bench_latency(args: argparse.Namespace) -> int:
    from backend.bench_latency import LatencyBenchError, bench_latency  # noqa: PLC0415

    try:
        figures = bench_latency(
            robot=args.robot,
            input_name=args.input,
            steps=args.steps,
            stall_ms=args.stall_ms,
            progress=lambda msg: print(msg, flush=True),
        )
    except LatencyBenchError as exc:
        print(f"soalab: error: {exc}", file=sys.stderr)
        return 1
    _emit(figures, f"bench latency ({args.robot}, input {args.input})", args.json)
    return 0


def _cmd_bench_view(args: argparse.Namespace) -> int:
    from backend.view.bench import bench_view  # noqa: PLC0415

    figures = bench_view(args.seconds)
    _emit(figures, "bench view", args.json)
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

    serve = sub.add_parser("serve", help="run the study service (twin + SQLite by default)")
    serve.add_argument("--host", default=None, help="listen address (default 127.0.0.1)")
    serve.add_argument("--port", type=int, default=None, help="panel port (default 8000)")
    serve.add_argument("--data-dir", type=Path, default=None, help="default ./data")
    serve.add_argument(
        "--robot",
        choices=["twin", "gen3", "gen3-emulator"],
        default=None,
        help="robot driver (default twin; gen3 needs Kinova's kortex_api, see README)",
    )
    serve.add_argument(
        "--robot-address",
        default=None,
        help="the Gen3's IP address (default 192.168.1.10; user and password from "
        "SOALAB_ROBOT_USERNAME / SOALAB_ROBOT_PASSWORD, default admin/admin)",
    )
    serve.add_argument(
        "--input",
        choices=["page", "server"],
        default=None,
        help="page: a browser tab's gamepad or keyboard (default); server: the stick and "
        "dial plugged into this computer (Linux, see `soalab devices`)",
    )
    serve.add_argument(
        "--rehearsal",
        action="store_true",
        help="a scripted participant drives every trial: a dry run of the protocol",
    )
    serve.add_argument(
        "--rehearsal-speed",
        type=float,
        default=None,
        metavar="X",
        help="with --rehearsal: run time X times faster than real time (1-20)",
    )
    serve.add_argument(
        "--control-in-process",
        action="store_true",
        help="run the control loop in the web server's process (default: a process of its "
        "own, so the web side's load cannot make it miss ticks)",
    )
    serve.set_defaults(func=_cmd_serve)

    export = sub.add_parser("export", help="write every table as CSV with its codebook")
    export.add_argument("--out", type=Path, required=True, help="output folder")
    export.add_argument("--data-dir", type=Path, default=None, help="default ./data")
    export.add_argument(
        "--format",
        choices=("csv", "parquet"),
        default="csv",
        help="csv (default) or parquet (the same tables and codebook; zstd)",
    )
    export.set_defaults(func=_cmd_export)

    analyze = sub.add_parser(
        "analyze", help="the paper's analyses RQ1-RQ6 of an export: report, figures, tables"
    )
    analyze.add_argument(
        "--export", type=Path, default=None, help="export folder or zip (CSV or Parquet)"
    )
    analyze.add_argument(
        "--data-dir", type=Path, default=None, help="export this study database, then analyse it"
    )
    analyze.add_argument(
        "--out",
        type=Path,
        default=None,
        help="report folder (default: <export>-report, or <data-dir>/analysis)",
    )
    analyze.add_argument("--json", action="store_true", help="last stdout line: results.json")
    analyze.set_defaults(func=_cmd_analyze)

    replay = sub.add_parser(
        "replay", help="recorded trials again in the 3D view, from the database or an export"
    )
    replay.add_argument(
        "--export", type=Path, default=None, help="export folder or zip (CSV or Parquet)"
    )
    replay.add_argument("--data-dir", type=Path, default=None, help="the study database's folder")
    replay.add_argument(
        "--trial",
        type=_positive(int),
        action="append",
        required=True,
        help="trial id; twice for two trials side by side (a perception pair)",
    )
    replay.add_argument("--host", default="127.0.0.1", help="listen address (default 127.0.0.1)")
    replay.add_argument("--port", type=int, default=8082, help="page port (default 8082)")
    replay.add_argument("--play", action="store_true", help="start playing at once")
    replay.set_defaults(func=_cmd_replay)

    sim = sub.add_parser(
        "simulate", help="one scripted trial on the twin (simulate trial), a cohort, study size"
    )

    def one_trial_args(p: argparse.ArgumentParser) -> None:
        trial_args(p, alpha_help="fixed alpha in [0, 1]; default: the participant's dial")
        p.add_argument("--dial", action="store_true", help="the participant turns the dial")
        p.add_argument("--realtime", action="store_true", help="run at wall-clock speed")
        p.add_argument("--timeout", type=_positive(float), default=60.0, help="seconds")
        p.set_defaults(func=_cmd_simulate)

    one_trial_args(sim)  # the bare command: one trial, as before
    sim_sub = sim.add_subparsers(dest="simulate")
    one_trial_args(sim_sub.add_parser("trial", help="one scripted trial on the twin"))
    cohort = sim_sub.add_parser(
        "cohort", help="a whole study with simulated participants, into one database"
    )
    cohort.add_argument("--participants", type=_positive(int), default=None, metavar="N")
    cohort.add_argument(
        "--data-dir",
        default=None,
        metavar="D",
        help="the study's folder (SQLite soalab.db in it), or a PostgreSQL URL",
    )
    cohort.add_argument("--seed", type=int, default=0, help="the cohort's seed (default 0)")
    cohort.add_argument(
        "--workers", type=_positive(int), default=None, help="processes (default: the cores)"
    )
    cohort.add_argument("--profile", type=Path, default=None, help="TOML participant profile")
    cohort.add_argument(
        "--print-profile", action="store_true", help="print the profile (defaults) as TOML"
    )
    cohort.add_argument(
        "--resume", action="store_true", help="continue a cut run in D (finished ones kept)"
    )
    cohort.add_argument(
        "--control-rate-hz",
        type=_positive(float),
        default=500.0,
        help="the twin's control rate (default 500 Hz, the service's; 100 for quick runs)",
    )
    cohort.add_argument("--json", action="store_true", help="last stdout line: one JSON object")
    cohort.set_defaults(func=_cmd_simulate_cohort)
    power = sim_sub.add_parser(
        "power", help="study size: the share of replicates where each planned test is significant"
    )
    power.add_argument("--participants", default="8,12,16,24,32", help="sizes, e.g. 8,12,16")
    power.add_argument("--replicates", type=_positive(int), default=500)
    power.add_argument("--profile", type=Path, default=None, help="TOML participant profile")
    power.add_argument("--seed", type=int, default=0)
    power.add_argument(
        "--data-dir",
        required=True,
        metavar="D",
        help="a simulated cohort's database (folder or URL): its trials are the bank",
    )
    power.add_argument("--figure", type=Path, default=None, help="write the power curve here (PNG)")
    power.add_argument(
        "--workers", type=_positive(int), default=None, help="processes (default: the cores)"
    )
    power.add_argument("--json", action="store_true", help="last stdout line: one JSON object")
    power.set_defaults(func=_cmd_simulate_power)

    plan = sub.add_parser("plan", help="the study plan a participant with this seed gets")
    plan.add_argument("--seed", type=_seed, required=True, help=f"0 to {MAX_SEED}")
    plan.add_argument("--json", action="store_true", help="print only the plan as one JSON line")
    plan.set_defaults(func=_cmd_plan)

    devices = sub.add_parser(
        "devices", help="input devices on this computer: axes, buttons, live values (Linux)"
    )
    devices.add_argument("--json", action="store_true", help="one JSON object per listing")
    devices.add_argument(
        "--watch", type=_positive(float), default=None, metavar="S", help="list again every S s"
    )
    devices.add_argument("--input-dir", default="/dev/input", help=argparse.SUPPRESS)
    devices.set_defaults(func=_cmd_devices)

    bench = sub.add_parser("bench", help="benchmarks").add_subparsers(dest="bench", required=True)
    loop = bench.add_parser("loop", help="the real-time control loop on the twin")
    loop.add_argument("--seconds", type=_positive(float), default=60.0)
    loop.add_argument("--rate", type=_positive(float), default=500.0, help="Hz")
    loop.add_argument("--seed", type=int, default=0)
    loop.add_argument(
        "--cpu-wakeup-latency-us",
        type=int,
        default=0,
        help="CPU wake-up latency limit held during the run, as `serve` does "
        "(µs; default 0; -1: no request, to compare)",
    )
    loop.add_argument("--json", action="store_true", help="last stdout line: one JSON object")
    loop.set_defaults(func=_cmd_bench_loop)
    bsim = bench.add_parser("sim", help="one scripted trial as fast as possible")
    trial_args(bsim, alpha_help="fixed alpha; default: the dial")
    bsim.set_defaults(func=_cmd_bench_sim)
    blim = bench.add_parser(
        "limits", help="the safety envelope measured under an adversarial input source"
    )
    blim.add_argument("--ticks", type=_positive(int), default=100_000)
    blim.add_argument("--seed", type=int, default=0)
    blim.add_argument("--workers", type=_positive(int), default=1, help="processes")
    blim.add_argument("--json", action="store_true", help="last stdout line: one JSON object")
    blim.set_defaults(func=_cmd_bench_limits)
    bexp = bench.add_parser("export", help="CSV export against sqlite3's own .mode csv")
    bexp.add_argument("--rows", type=_positive(int), default=10_000_000)
    bexp.add_argument("--db", type=Path, default=None, help="reuse or keep this sample database")
    bexp.add_argument("--workers", type=_positive(int), default=2)
    bexp.add_argument("--repeat", type=_positive(int), default=1)
    bexp.add_argument(
        "--format",
        choices=("csv", "parquet"),
        default="csv",
        help=(
            "csv: against sqlite3's CLI, on noisy random doubles; parquet: size and time "
            "against our CSV, on samples shaped like the twin's recordings (smooth TCP "
            "paths at 500 Hz, alpha mostly constant, flags mostly false)"
        ),
    )
    bexp.add_argument("--json", action="store_true", help="last stdout line: one JSON object")
    bexp.set_defaults(func=_cmd_bench_export)
    ban = bench.add_parser(
        "analyze", help="soalab analyze on a synthetic study (time and peak memory)"
    )
    ban.add_argument("--participants", type=_positive(int), default=24)
    ban.add_argument("--repeat", type=_positive(int), default=3)
    ban.add_argument("--keep", type=Path, default=None, help="keep the export and report here")
    ban.add_argument("--json", action="store_true", help="last stdout line: one JSON object")
    ban.set_defaults(func=_cmd_bench_analyze)
    bwr = bench.add_parser("writer", help="the sample writer's sustained rate and commit lag")
    bwr.add_argument("--seconds", type=_positive(float), default=5.0)
    bwr.add_argument("--rate", type=_positive(float), default=500.0, help="sample rate, Hz")
    bwr.add_argument("--url", default=None, help="database URL (default: a temp SQLite file)")
    bwr.add_argument("--json", action="store_true", help="last stdout line: one JSON object")
    bwr.set_defaults(func=_cmd_bench_writer)
    bct = bench.add_parser(
        "cohort-tick",
        help="one simulated participant as a cohort worker runs it: simulated s per CPU s",
    )
    bct.add_argument(
        "--trials", type=_positive(int), default=None, help="stop after N trials (default: all)"
    )
    bct.add_argument("--seed", type=int, default=0, help="the cohort's seed")
    bct.add_argument("--json", action="store_true", help="last stdout line: one JSON object")
    bct.set_defaults(func=_cmd_bench_cohort_tick)
    bsrv = bench.add_parser(
        "serve", help="the running service with the panel and display open in Chromium"
    )
    bsrv.add_argument("--seconds", type=_positive(float), default=30.0)
    bsrv.add_argument(
        "--stress",
        action="store_true",
        help="run twice: as is, then under 80 MB bodies, a large export, 20 polling pages "
        "and an API fuzzer; both side by side",
    )
    bsrv.add_argument(
        "--export-samples",
        type=_positive(int),
        default=10_000_000,
        help="with --stress: synthetic samples seeded into the database for the export",
    )
    bsrv.add_argument(
        "--control-in-process",
        action="store_true",
        help="serve with the control loop in the web server's process (for comparison)",
    )
    bsrv.add_argument("--json", action="store_true", help="last stdout line: one JSON object")
    bsrv.set_defaults(func=_cmd_bench_serve)
    blat = bench.add_parser(
        "latency",
        help="stick steps through the service to the participant display's page, per stage",
    )
    blat.add_argument("--robot", choices=("twin", "gen3-emulator"), default="twin")
    blat.add_argument(
        "--input",
        choices=("page", "server"),
        default="page",
        help="page: a faked gamepad in the panel; server: synthetic evdev stick reports",
    )
    blat.add_argument("--steps", type=_positive(int), default=20)
    blat.add_argument(
        "--stall-ms",
        type=float,
        default=0.0,
        help="block the event loop this long in every state push (shows a stall)",
    )
    blat.add_argument("--json", action="store_true", help="last stdout line: one JSON object")
    blat.set_defaults(func=_cmd_bench_latency)
    bview = bench.add_parser("view", help="3D view frame times and their effect on the loop")
    bview.add_argument("--seconds", type=_positive(float), default=5.0)
    bview.add_argument("--json", action="store_true", help="last stdout line: one JSON object")
    bview.set_defaults(func=_cmd_bench_view)
    return parser


def _summarise_repeated_warnings(handlers: Sequence[logging.Handler]) -> None:
    """One line every few seconds for a warning that repeats (``backend.log_summary``).

    Only on ``handlers``, the ones the command line set up itself: a host that
    configured logging before (a test run, an embedding program) keeps every line.
    """
    import atexit  # noqa: PLC0415

    from backend.log_summary import flush_into, install  # noqa: PLC0415

    for handler in handlers:
        atexit.register(flush_into, install(handler), handler)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``soalab`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    before = list(logging.getLogger().handlers)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    _summarise_repeated_warnings([h for h in logging.getLogger().handlers if h not in before])
    try:
        return int(args.func(args))
    except (SimError, ValueError, RobotError) as exc:
        print(f"soalab: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("soalab: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
