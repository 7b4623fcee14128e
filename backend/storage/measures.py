"""A trial's measures from its samples, in one streaming pass (chunks in tick order).

``TrialMeasures`` is fed the samples of one trial in tick order, a chunk of
rows at a time (``add``), and gives the measures stored in ``trials``
(``result``). Memory does not grow with the trial. The rules, which the
export's codebook quotes:

- ``path_length_m``: sum over consecutive samples of |Δp_tcp| (m, base
  frame); a step with a NULL (non-finite) coordinate is skipped.
- ``path_length_to_grasp_m``: the same sum over the steps that end before the
  first sample whose grasp phase is not ``idle`` (the grasp button started the
  robot's approach, close and lift): the participant's own trajectory. The
  whole path when no grasp started.
- ``alpha_changes``: changes of alpha as a person makes them. A sample whose
  alpha differs from the previous sample's is a changed sample; a run of
  changed samples with pauses of at most ``CHANGE_PAUSE_S`` between them is
  one change (one turn of the dial, or several key presses in a row).
- ``alpha_start``, ``alpha_final``: alpha of the first and of the last sample
  (NULL alpha skipped); ``alpha_min``, ``alpha_max``: its extremes.
- ``alpha_perceptible_change``: ``alpha_max − alpha_min ≥ PERCEPTIBLE_RANGE``
  (the smallest Δ the paper found perceived), compared with a tolerance of
  ``RANGE_TOLERANCE`` so that 0.7 − 0.5 counts as 0.2.
- ``alpha_mean``, ``alpha_std``: mean and population standard deviation
  (ddof = 0) of alpha, NULL alpha skipped. When alpha never changed they are
  exactly the constant and exactly 0 (not a rounding residue such as 1e-16).
- ``theta_d_mean_rad``: mean disagreement angle (rad) over the samples where
  it is defined (NULL skipped); NULL when it never is.
- ``duration_s``: loop time from the first to the last sample (s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import numpy.typing as npt

#: Longest pause (s) between changed samples that still belong to one change of alpha.
CHANGE_PAUSE_S: Final = 0.5
#: Smallest range of alpha (max − min) that counts as a perceptible change (the paper's Δ).
PERCEPTIBLE_RANGE: Final = 0.2
#: Tolerance of the perceptible-range comparison (absorbs the rounding of max − min).
RANGE_TOLERANCE: Final = 1e-9

FloatArray = npt.NDArray[np.float64]


def _f(x: float) -> float | None:
    return x if math.isfinite(x) else None


@dataclass(frozen=True)
class TrialMetrics:
    """What ``TrialMeasures`` found in a trial's samples (units as in ``trials``)."""

    samples_count: int
    duration_s: float | None
    path_length_m: float | None
    path_length_to_grasp_m: float | None
    alpha_mean: float | None
    alpha_std: float | None
    alpha_changes: int
    alpha_start: float | None
    alpha_final: float | None
    alpha_min: float | None
    alpha_max: float | None
    alpha_perceptible_change: bool | None
    theta_d_mean_rad: float | None

    def as_columns(self) -> dict[str, Any]:
        """The metrics as ``trials`` column values."""
        return dict(self.__dict__)


def count_changes(change_t: FloatArray, last_change_t: float | None) -> int:
    """How many changes start among changed samples at loop times ``change_t`` (s, sorted).

    ``last_change_t`` is the time of the previous changed sample (an earlier
    chunk), None when there was none. A changed sample starts a new change when
    more than ``CHANGE_PAUSE_S`` passed since the previous changed sample.
    """
    if change_t.size == 0:
        return 0
    gaps = np.diff(change_t)
    new = int(np.count_nonzero(gaps > CHANGE_PAUSE_S))
    first_new = last_change_t is None or change_t[0] - last_change_t > CHANGE_PAUSE_S
    return new + int(first_new)


class TrialMeasures:
    """Accumulates one trial's measures over chunks of samples in tick order."""

    def __init__(self) -> None:
        self.count = 0
        self.t_first = self.t_last = math.nan
        self.path = 0.0
        self.path_to_grasp = 0.0
        self.grasp_started = False
        self.alpha_n = 0
        self.alpha_mean = math.nan
        self.alpha_m2 = 0.0  # sum of squared deviations from the mean (Chan et al.'s combination)
        self.alpha_start = math.nan
        self.alpha_final = math.nan
        self.alpha_min = math.inf
        self.alpha_max = -math.inf
        self.changes = 0
        self.last_change_t: float | None = None
        self.theta_sum = 0.0
        self.theta_n = 0
        self._prev_p: FloatArray | None = None
        self._prev_alpha: float | None = None

    def add(
        self,
        t: FloatArray,
        alpha: FloatArray,
        theta_d: FloatArray,
        p_tcp: FloatArray,
        grasping: FloatArray,
    ) -> None:
        """Add the next chunk: loop times (s), alpha, theta_d (rad, NaN = undefined),
        TCP positions (m, shape (n, 3)) and whether the grasp phase is not idle (0/1).

        NULL values come as NaN.
        """
        n = int(t.shape[0])
        if n == 0:
            return
        if self.count == 0:
            self.t_first = float(t[0])
        self.t_last = float(t[-1])
        self.count += n
        # Steps ending at each sample of the chunk (the first sample of the trial has none).
        if self._prev_p is None:
            steps = np.concatenate(([0.0], np.linalg.norm(np.diff(p_tcp, axis=0), axis=1)))
        else:
            steps = np.linalg.norm(np.diff(np.vstack((self._prev_p, p_tcp)), axis=0), axis=1)
        self._prev_p = p_tcp[-1:]
        self.path += float(np.nansum(steps))
        if not self.grasp_started:
            started = np.flatnonzero(grasping > 0.5)
            k0 = int(started[0]) if started.size else n
            self.path_to_grasp += float(np.nansum(steps[:k0]))
            self.grasp_started = started.size > 0
        self._add_alpha(t, alpha)
        ok_t = ~np.isnan(theta_d)
        self.theta_n += int(ok_t.sum())
        self.theta_sum += float(theta_d[ok_t].sum())

    def _add_alpha(self, t: FloatArray, alpha: FloatArray) -> None:
        # Changed samples: alpha differs from the previous sample's (two NULLs do not differ).
        if self._prev_alpha is None:
            prev, cur, t_cur = alpha[:-1], alpha[1:], t[1:]
        else:
            prev = np.concatenate(([self._prev_alpha], alpha[:-1]))
            cur, t_cur = alpha, t
        changed = (prev != cur) & ~(np.isnan(prev) & np.isnan(cur))
        change_t = t_cur[changed]
        self.changes += count_changes(change_t, self.last_change_t)
        if change_t.size:
            self.last_change_t = float(change_t[-1])
        self._prev_alpha = float(alpha[-1])
        good = alpha[~np.isnan(alpha)]
        if not good.size:
            return
        if math.isnan(self.alpha_start):
            self.alpha_start = float(good[0])
        self.alpha_final = float(good[-1])
        self.alpha_min = min(self.alpha_min, float(good.min()))
        self.alpha_max = max(self.alpha_max, float(good.max()))
        nb = int(good.size)
        mb = float(good.mean())
        m2b = float(np.dot(good - mb, good - mb))
        if self.alpha_n == 0:
            self.alpha_mean, self.alpha_m2 = mb, m2b
        else:
            delta = mb - self.alpha_mean
            tot = self.alpha_n + nb
            self.alpha_mean += delta * nb / tot
            self.alpha_m2 += m2b + delta * delta * self.alpha_n * nb / tot
        self.alpha_n += nb

    def result(self) -> TrialMetrics:
        """The measures of the samples added so far (see the module doc)."""
        n = self.alpha_n
        if n and self.alpha_min == self.alpha_max:  # never changed: exact, no rounding residue
            mean, std = self.alpha_min, 0.0
        elif n:
            mean, std = self.alpha_mean, math.sqrt(self.alpha_m2 / n)
        else:
            mean = std = math.nan
        has = self.count > 0
        return TrialMetrics(
            samples_count=self.count,
            duration_s=_f(self.t_last - self.t_first) if has else None,
            path_length_m=self.path if has else None,
            path_length_to_grasp_m=self.path_to_grasp if has else None,
            alpha_mean=_f(mean),
            alpha_std=_f(std),
            alpha_changes=self.changes,
            alpha_start=_f(self.alpha_start),
            alpha_final=_f(self.alpha_final),
            alpha_min=_f(self.alpha_min) if n else None,
            alpha_max=_f(self.alpha_max) if n else None,
            alpha_perceptible_change=(
                self.alpha_max - self.alpha_min >= PERCEPTIBLE_RANGE - RANGE_TOLERANCE
                if n
                else None
            ),
            theta_d_mean_rad=_f(self.theta_sum / self.theta_n) if self.theta_n else None,
        )
