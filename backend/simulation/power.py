"""Study size: for each number of participants, how often each planned test comes out significant.

A replicate of N participants draws N new simulated people from the profile
(``SimulatedParticipant``), each with the plan their seed gives (its five
perception rounds: the rated trial's alpha), takes each rated trial's
physical outcomes (trajectory length to the grasp, mean θd) from the bank of
simulated trials at that alpha (``backend.simulation.bank``) and lets the
person answer the four SoA items about it. On those answers it runs the
paper's planned tests, as ``backend.analysis.rq`` does: a Kruskal–Wallis test
of each SoA item across the five alphas (RQ2), Pearson's correlation of the
mean SoA with the trajectory length (RQ3) and of the mean θd with the mean SoA
(RQ4). The power of a test at N is the share of replicates with p < 0.05.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Final

import numpy as np
from scipy import stats

from backend.simulation.bank import TrialBank, load_bank
from backend.simulation.participant import SimulatedParticipant, stream
from backend.simulation.profile import SOA_ITEM_IDS, SimulationProfile
from backend.study.instruments import SOA
from backend.study.plan import ALPHA_LEVELS, MAX_SEED, plan_perception_rounds

#: Significance level of every planned test.
ALPHA_LEVEL: Final = 0.05
#: Each SoA item's score of a raw answer: the number, mirrored on 1-5 when reverse-coded
#: (``backend.study.instruments.score``, which the tablet's path stores).
_REVERSED: Final[dict[str, bool]] = {item.id: item.reverse for item in SOA.items}
#: The planned tests, in the table's order.
TESTS: Final[tuple[str, ...]] = (
    *(f"rq2_kruskal_{item}" for item in SOA_ITEM_IDS),
    "rq3_pearson_soa_path",
    "rq4_pearson_theta_soa",
)


def replicate_seed(seed: int, participants: int, replicate: int, index: int) -> int:
    """The plan seed of participant ``index`` of one replicate."""
    rng = stream(seed, "power", participants, replicate, index)
    return int(rng.integers(0, MAX_SEED, endpoint=True))


def replicate_pvalues(
    participants: int, replicate: int, *, seed: int, profile: SimulationProfile, bank: TrialBank
) -> dict[str, float]:
    """One replicate's p-value of each planned test (NaN where a test is undefined)."""
    alphas, paths, thetas = [], [], []
    scores: dict[str, list[float]] = {item: [] for item in SOA_ITEM_IDS}
    for i in range(participants):
        pseed = replicate_seed(seed, participants, replicate, i)
        person = SimulatedParticipant(pseed, profile)
        rng = stream(pseed, "bank")
        for r in plan_perception_rounds(pseed):
            path, theta = bank.draw(r.alpha_second, rng)
            answers = person.soa_answers(r.round, r.alpha_second, theta)
            alphas.append(r.alpha_second)
            paths.append(path)
            thetas.append(theta)
            for item_id, raw in answers.items():
                scores[item_id].append(6.0 - int(raw) if _REVERSED[item_id] else float(int(raw)))
    alpha_arr = np.asarray(alphas)
    out: dict[str, float] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for item_id, values in scores.items():
            v = np.asarray(values)
            groups = [v[np.isclose(alpha_arr, a)] for a in ALPHA_LEVELS]
            try:
                out[f"rq2_kruskal_{item_id}"] = float(stats.kruskal(*groups).pvalue)
            except ValueError:  # every answer the same
                out[f"rq2_kruskal_{item_id}"] = float("nan")
        soa_mean = np.mean([scores[i] for i in SOA_ITEM_IDS], axis=0)
        out["rq3_pearson_soa_path"] = _pearson_p(soa_mean, np.asarray(paths))
        out["rq4_pearson_theta_soa"] = _pearson_p(np.asarray(thetas), soa_mean)
    return out


def _pearson_p(x: np.ndarray, y: np.ndarray) -> float:
    if np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    return float(stats.pearsonr(x, y).pvalue)


_BANK: TrialBank | None = None
_PROFILE: SimulationProfile | None = None


def _init(bank: TrialBank, profile_json: str) -> None:
    global _BANK, _PROFILE  # noqa: PLW0603 - a worker process's read-only inputs
    _BANK = bank
    _PROFILE = SimulationProfile.model_validate_json(profile_json)


def _job(task: tuple[int, int, int]) -> tuple[int, dict[str, float]]:
    participants, replicate, seed = task
    assert _BANK is not None and _PROFILE is not None
    return participants, replicate_pvalues(
        participants, replicate, seed=seed, profile=_PROFILE, bank=_BANK
    )


def run_power(
    sizes: Sequence[int],
    *,
    replicates: int,
    bank_url: str,
    profile: SimulationProfile | None = None,
    seed: int = 0,
    figure: Path | None = None,
    workers: int | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """The power of each planned test at each size (see the module docstring); JSON-ready."""
    profile = profile or SimulationProfile()
    bank = load_bank(bank_url)
    t0 = time.perf_counter()
    tasks = [(n, r, seed) for n in sizes for r in range(replicates)]
    workers = workers or os.cpu_count() or 1
    significant = {n: dict.fromkeys(TESTS, 0) for n in sizes}
    ctx = mp.get_context("spawn")
    done = 0
    with ctx.Pool(workers, initializer=_init, initargs=(bank, profile.model_dump_json())) as pool:
        for n, pvalues in pool.imap_unordered(_job, tasks, chunksize=8):
            for test, p in pvalues.items():
                significant[n][test] += int(p < ALPHA_LEVEL)  # NaN: not significant
            done += 1
            if progress is not None and done % max(1, len(tasks) // 10) == 0:
                progress(f"power: {done}/{len(tasks)} replicates")
    result: dict[str, Any] = {
        "sizes": list(sizes),
        "replicates": replicates,
        "alpha_level": ALPHA_LEVEL,
        "bank_trials_per_alpha": {f"{a:g}": k for a, k in bank.sizes.items()},
        "power": {t: [significant[n][t] / replicates for n in sizes] for t in TESTS},
        "wall_s": round(time.perf_counter() - t0, 1),
        "workers": workers,
    }
    if figure is not None:
        power_figure(result, figure)
        result["figure"] = str(figure)
    return result


LABELS: Final[dict[str, str]] = {
    "rq2_kruskal_obey": "RQ2 Kruskal–Wallis: obey",
    "rq2_kruskal_control": "RQ2 Kruskal–Wallis: control",
    "rq2_kruskal_intended": "RQ2 Kruskal–Wallis: intended",
    "rq2_kruskal_movement": "RQ2 Kruskal–Wallis: movement",
    "rq3_pearson_soa_path": "RQ3 Pearson: SoA vs path length",
    "rq4_pearson_theta_soa": "RQ4 Pearson: θd vs SoA",
}


def power_figure(result: dict[str, Any], path: Path) -> None:
    """The power curve: each test's power against the number of participants (PNG)."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=100)
    for test in TESTS:
        ax.plot(result["sizes"], result["power"][test], marker="o", label=LABELS[test])
    ax.axhline(0.8, color="grey", linestyle="--", linewidth=1)
    ax.set_xlabel("participants")
    ax.set_ylabel(f"power (share of {result['replicates']} replicates with p < {ALPHA_LEVEL})")
    ax.set_ylim(0, 1.02)
    ax.set_title("Simulated study size (default profile): power of the planned tests")
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def power_report(result: dict[str, Any], emit: Callable[[str], None]) -> None:
    """The power table for a person to read."""
    sizes = result["sizes"]
    emit(f"power at p < {result['alpha_level']} over {result['replicates']} replicates")
    emit(f"  {'test':<34}" + "".join(f"{f'N={n}':>8}" for n in sizes))
    for test in TESTS:
        emit(f"  {LABELS[test]:<34}" + "".join(f"{p:>8.2f}" for p in result["power"][test]))
    emit(f"  wall {result['wall_s']} s, {result['workers']} worker(s)")
