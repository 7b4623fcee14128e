"""The trial measures' rules, as properties: any chunking gives the same measures."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.storage.measures import CHANGE_PAUSE_S, TrialMeasures

_alphas = st.sampled_from([0.0, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0, math.nan])


@st.composite
def _trials(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]:
    n = draw(st.integers(1, 40))
    gaps = draw(st.lists(st.sampled_from([0.002, 0.1, 0.5, 0.6, 2.0]), min_size=n, max_size=n))
    t = np.cumsum(gaps)
    alpha = np.array(draw(st.lists(_alphas, min_size=n, max_size=n)))
    grasp_at = draw(st.integers(0, n))
    grasping = (np.arange(n) >= grasp_at).astype(float)
    cuts = sorted(draw(st.lists(st.integers(1, max(1, n - 1)), max_size=4, unique=True)))
    return t, alpha, grasping, cuts


def _reference_changes(t: np.ndarray, alpha: np.ndarray) -> int:
    """Changes counted one sample at a time, as the rule reads."""
    changes, last = 0, None
    for k in range(1, len(t)):
        a, b = alpha[k - 1], alpha[k]
        if a == b or (math.isnan(a) and math.isnan(b)):
            continue
        if last is None or t[k] - last > CHANGE_PAUSE_S:
            changes += 1
        last = t[k]
    return changes


@settings(max_examples=200, deadline=None)
@given(_trials())
def test_measures_do_not_depend_on_the_chunks_and_count_changes_by_the_rule(trial):
    t, alpha, grasping, cuts = trial
    n = len(t)
    p = np.column_stack((np.arange(n) * 0.01, np.zeros(n), np.zeros(n)))
    theta = np.full(n, 0.1)
    whole = TrialMeasures()
    whole.add(t, alpha, theta, p, grasping)
    chunked = TrialMeasures()
    for lo, hi in zip([0, *cuts], [*cuts, n], strict=True):
        chunked.add(t[lo:hi], alpha[lo:hi], theta[lo:hi], p[lo:hi], grasping[lo:hi])
    a, b = whole.result(), chunked.result()
    assert a.alpha_changes == b.alpha_changes == _reference_changes(t, alpha)
    for name in ("path_length_m", "path_length_to_grasp_m", "alpha_mean", "alpha_std"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None and y is None) or math.isclose(x, y, rel_tol=1e-12, abs_tol=1e-15)
    good = alpha[~np.isnan(alpha)]
    first_grasp = int(np.argmax(grasping > 0)) if grasping.any() else n
    # Steps of 0.01 m end at samples 1 .. first_grasp - 1 before the grasp starts.
    assert math.isclose(b.path_length_to_grasp_m, 0.01 * max(0, first_grasp - 1), abs_tol=1e-12)
    if good.size:
        assert (b.alpha_start, b.alpha_final) == (good[0], good[-1])
        assert (b.alpha_min, b.alpha_max) == (good.min(), good.max())
        if good.min() == good.max():
            assert b.alpha_std == 0.0 and b.alpha_mean == good[0]
        assert b.alpha_perceptible_change is bool(good.max() - good.min() >= 0.2 - 1e-9)
    else:
        assert b.alpha_start is None and b.alpha_perceptible_change is None
