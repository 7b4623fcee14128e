"""Draw the README's pictures of the agency cap and of goal inference.

    MENAGERIE_ROOT=... uv run python docs/assistance_figures.py --out docs/img

- ``agency_cap.png``: scripted-participant trials on the twin at alpha fixed 0.9,
  without the cap and under it at several theta_max: each tick's theta_d (driven
  ticks, the workspace box not binding) against theta_max, with the line
  theta_d = theta_max, and the share of ticks where the cap bound. Prints the figures.
- ``goal_posterior.png``: the goal filter (its default settings, 500 Hz) on a
  user who drives straight at the cylinder for 1.2 s, then turns to the golf
  ball: each candidate's posterior over time, the threshold, and which goal the
  robot assisted toward.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import matplotlib as mpl

mpl.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from backend.control.goal_inference import (
    GoalInferenceConfig,
    inferred_goal,
    uniform_posterior,
    update_posterior,
)
from backend.control.loop import LoopConfig
from backend.control.scripted_trial import run_scripted_trial
from backend.robots.twin import TwinRobot
from sim.tasks import START_TCP_POSITION, goal_position

THETA_MAX_DEG = (10.0, 20.0, 30.0, 45.0)
ALPHA = 0.9
SEEDS = (1, 2, 3)


def _theta_d_deg(samples: list) -> np.ndarray:
    return np.degrees(
        [
            s.theta_d
            for s in samples
            if not math.isnan(s.theta_d) and not s.workspace_limited and s.grasp_phase == "idle"
        ]
    )


def agency_cap_figure(out: Path) -> None:
    """theta_d against theta_max, on the twin."""
    robot = TwinRobot(control_rate_hz=500.0)
    robot.connect()
    rows: list[tuple[str, np.ndarray, float]] = []
    for theta_max in (None, *THETA_MAX_DEG):
        thetas, bound, n = [], 0, 0
        for seed in SEEDS:

            def setup(loop, theta_max=theta_max):
                loop.set_agency_cap(None if theta_max is None else math.radians(theta_max))

            result = run_scripted_trial(
                robot,
                "cylinder",
                "far",
                seed=seed,
                config=LoopConfig(alpha_fixed=ALPHA),
                timeout_s=20.0,
                setup=setup,
            )
            samples = result.samples.samples
            thetas.append(_theta_d_deg(samples))
            bound += sum(s.alpha_capped for s in samples)
            n += len(samples)
        label = "no cap" if theta_max is None else f"{theta_max:g}°"
        rows.append((label, np.concatenate(thetas), bound / n))
    robot.disconnect()

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    positions = [0.0, *THETA_MAX_DEG]
    ax.violinplot([r[1] for r in rows], positions=positions, widths=6, showmedians=True)
    ax.plot([0, 50], [0, 50], "k--", lw=1, label="θd = θmax")
    ax.set_xticks(positions, [r[0] for r in rows])
    ax.set_xlabel("θmax of the agency cap (no cap at the left)")
    ax.set_ylabel("θd per tick (°)")
    ax.set_title(f"Agency cap on the twin: α requested {ALPHA}, cylinder far, {len(SEEDS)} seeds")
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(out / "agency_cap.png")
    plt.close(fig)
    print(f"alpha requested {ALPHA}, cylinder/far, seeds {SEEDS}:")
    for label, theta, share in rows:
        print(
            f"  {label:>7}: theta_d median {np.median(theta):5.1f} deg, "
            f"p99 {np.percentile(theta, 99):5.1f} deg, max {theta.max():5.1f} deg; "
            f"cap bound on {share:.0%} of ticks"
        )


def goal_posterior_figure(out: Path) -> None:
    """The posterior over a switching approach (the pure filter, kinematic TCP)."""
    config = GoalInferenceConfig()
    goals = (
        tuple(goal_position("cylinder", "near").tolist()),
        tuple(goal_position("golf_ball", "near").tolist()),
    )
    dt = 1.0 / 500.0
    p = np.array(START_TCP_POSITION, dtype=float)
    post = uniform_posterior(2)
    t_switch, t_end = 1.2, 4.0
    times, posts, chosen = [], [], []
    for k in range(round(t_end / dt)):
        t = k * dt
        target = np.array(goals[0] if t < t_switch else goals[1])
        d = target - p
        dist = float(np.linalg.norm(d))
        a_user = d / dist * 0.1 if dist > 0.01 else np.zeros(3)
        post = update_posterior(post, tuple(p), tuple(a_user), goals, dt, config)
        p = p + a_user * dt
        times.append(t)
        posts.append(post)
        chosen.append(inferred_goal(post, config.threshold))
    posts_arr = np.array(posts)
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=120)
    ax.plot(times, posts_arr[:, 0], label="P(cylinder, near)")
    ax.plot(times, posts_arr[:, 1], label="P(golf ball, near)")
    ax.axhline(config.threshold, color="k", ls=":", lw=1, label=f"threshold {config.threshold}")
    ax.axvline(t_switch, color="grey", lw=1)
    ax.text(t_switch + 0.03, 0.05, "user turns to the golf ball", color="grey")
    unsure = np.array([c is None for c in chosen])
    ax.fill_between(times, 0, 1, where=unsure, color="0.9", label="no assistance (a_robot = 0)")
    ax.set_ylim(0, 1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("posterior")
    ax.set_title("Goal inference over a switching approach (500 Hz)")
    ax.legend(loc="center right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "goal_posterior.png")
    plt.close(fig)
    first = next(t for t, c in zip(times, chosen, strict=True) if c == 0)
    back = next(t for t, c in zip(times, chosen, strict=True) if t > t_switch and c == 1)
    print(
        f"goal posterior: cylinder inferred at {first:.2f} s; after the turn at {t_switch} s "
        f"no assistance until the golf ball is inferred at {back:.2f} s"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/img"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    goal_posterior_figure(args.out)
    agency_cap_figure(args.out)


if __name__ == "__main__":
    main()
