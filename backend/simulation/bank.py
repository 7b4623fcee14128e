"""A bank of simulated trial outcomes per condition, for the study-size analysis.

The planned tests of RQ2-RQ4 use, per participant and perception round, the
rated trial's alpha (the condition), its trajectory length to the grasp and
its mean disagreement angle θd, and the four SoA answers about it. Only the
two physical outcomes need the twin; ``TrialBank`` holds them per alpha, taken
from the perception-test trials of a simulated cohort's database (both trials
of each round: they are the same task at a fixed alpha, and the participant
drives both alike). ``power`` then draws a replicate's trials from the bank
instead of simulating their physics again.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sqlalchemy import select

from backend.storage.db import make_engine
from backend.storage.models import Trial
from backend.study.plan import ALPHA_LEVELS


class BankError(ValueError):
    """No usable bank (no simulated perception trials at some alpha)."""


@dataclass(frozen=True)
class TrialBank:
    """Per alpha level: the trials' path length to the grasp (m) and mean θd (rad)."""

    path_length_to_grasp_m: dict[float, np.ndarray]
    theta_d_mean_rad: dict[float, np.ndarray]

    @property
    def sizes(self) -> dict[float, int]:
        """How many trials the bank holds per alpha."""
        return {a: int(v.size) for a, v in self.path_length_to_grasp_m.items()}

    def draw(self, alpha: float, rng: np.random.Generator) -> tuple[float, float]:
        """One trial's (path length to grasp in m, mean θd in rad) at ``alpha``, at random."""
        paths = self.path_length_to_grasp_m[alpha]
        i = int(rng.integers(0, paths.size))
        return float(paths[i]), float(self.theta_d_mean_rad[alpha][i])


def load_bank(url: str) -> TrialBank:
    """The perception-test trials (ended normally, with both outcomes) of the database ``url``."""
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(
                select(Trial.alpha_initial, Trial.path_length_to_grasp_m, Trial.theta_d_mean_rad)
                .where(Trial.phase == "perception", Trial.status == "ok")
                .where(Trial.path_length_to_grasp_m.is_not(None))
                .where(Trial.theta_d_mean_rad.is_not(None))
            ).all()
    finally:
        engine.dispose()
    paths: dict[float, list[float]] = {a: [] for a in ALPHA_LEVELS}
    thetas: dict[float, list[float]] = {a: [] for a in ALPHA_LEVELS}
    for alpha, path, theta in rows:
        level = min(ALPHA_LEVELS, key=lambda a: abs(a - alpha))
        if abs(level - alpha) < 1e-6 and path is not None and theta is not None:
            paths[level].append(float(path))
            thetas[level].append(float(theta))
    empty = [a for a in ALPHA_LEVELS if not paths[a]]
    if empty:
        raise BankError(
            f"the database at {url} has no simulated perception trial at alpha "
            f"{', '.join(f'{a:g}' for a in empty)}: run `soalab simulate cohort` into it first"
        )
    return TrialBank(
        {a: np.asarray(v) for a, v in paths.items()},
        {a: np.asarray(v) for a, v in thetas.items()},
    )
