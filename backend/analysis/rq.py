"""The paper's analyses RQ1–RQ6 (its Results and Appendix), from the selected data.

Each ``rqN`` returns ``(result, tables)``: ``result`` is JSON-ready (the keys of
results.json), ``tables`` the pandas tables written to ``tables/``. The tests
come from scipy (``kruskal``, ``pearsonr``) and scikit-posthocs
(``posthoc_conover`` with ``p_adjust="holm"``), the histogram from numpy;
nothing here re-implements them. A test without enough data gives ``None``
for its figures and a ``reason`` saying why; the rest still runs.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any, Final

import numpy as np
import pandas as pd
import scikit_posthocs as sp
from scipy import stats

from backend.analysis.selection import ALPHAS, DELTAS, SOA_ITEMS

#: Absolute tolerance of the RQ5 and RQ6 thresholds (within 0.05 of 0.5, at least 0.95): a mean α
#: of 0.55 is 0.050000000000000044 from 0.5 in binary floating point and counts as within.
THRESHOLD_TOL: Final = 1e-9
#: RQ5: mean α "near 0.5" within this distance.
NEAR_HALF: Final = 0.05
#: RQ5: mean α "near 1" from this value.
NEAR_ONE: Final = 0.95
#: RQ6: a perceptible change of α: standard deviation at least this. The paper: a Δ of
#: 0.2 is perceived, the std of a trial with one change of 0.2 (half the time each way) is 0.1.
PERCEPTIBLE_STD: Final = 0.1
#: RQ5: the histogram's bin edges, 0 to 1 in steps of 0.1 (11 edges, 10 bins).
ALPHA_BINS: Final = np.linspace(0.0, 1.0, 11)

Result = tuple[dict[str, Any], dict[str, pd.DataFrame]]

NOT_ENOUGH: Final = "not enough data"


def num(x: Any) -> float | None:
    """A finite float, or None (for JSON: NaN and missing become null)."""
    if x is None:
        return None
    v = float(x)
    return v if math.isfinite(v) else None


def share(mask: pd.Series | np.ndarray, n: int) -> float | None:
    """The share of True in ``mask`` among ``n`` (None when n is 0)."""
    return float(np.count_nonzero(mask)) / n if n else None


# -- RQ1 ------------------------------------------------------------------------------------


def rq1(perception: pd.DataFrame) -> Result:
    """Per Δ: the share answered correctly, with the wrong trial, and wrongly "equal".

    ``perception``: the answered rounds (``delta``, ``answer``, ``correct``). At
    Δ = 0 "equal" is the right answer, so ``equal_wrong`` is 0 there.
    """
    rows = []
    for delta in DELTAS:
        d = perception[np.isclose(perception["delta"], delta)]
        n = len(d)
        correct = d["correct"].astype(float) == 1
        equal = d["answer"] == "equal"
        rows.append(
            {
                "delta": delta,
                "n": n,
                "correct": share(correct, n),
                "wrong": share(~correct & ~equal, n),
                "equal_wrong": share(~correct & equal, n),
            }
        )
    table = pd.DataFrame(rows)
    result: dict[str, Any] = {"by_delta": rows}
    if not len(perception):
        result["reason"] = f"{NOT_ENOUGH}: no answered perception round"
    return result, {"rq1_by_delta": table}


# -- RQ2 ------------------------------------------------------------------------------------


def _groups(scores: pd.DataFrame) -> list[np.ndarray]:
    return [scores.loc[scores["alpha"] == a, "score"].to_numpy(float) for a in ALPHAS]


def kruskal(scores: pd.DataFrame) -> dict[str, Any]:
    """Kruskal–Wallis H over the α groups that have answers: H, p, df (groups − 1), N."""
    groups = [g for g in _groups(scores) if len(g)]
    n = int(sum(len(g) for g in groups))
    out: dict[str, Any] = {"H": None, "p": None, "df": None, "N": n}
    if len(groups) < 2:
        out["reason"] = f"{NOT_ENOUGH}: answers at {len(groups)} α (at least 2 needed)"
        return out
    if np.unique(np.concatenate(groups)).size < 2:
        out["reason"] = f"{NOT_ENOUGH}: every answer is the same (H is undefined)"
        return out
    res = stats.kruskal(*groups)
    out.update(H=num(res.statistic), p=num(res.pvalue), df=len(groups) - 1)
    return out


def conover_holm(scores: pd.DataFrame) -> tuple[list[list[float | None]] | None, str | None]:
    """Conover–Iman post-hoc p values, Holm-corrected, as a 5×5 list in ``ALPHAS`` order.

    Rows and columns of an α without answers are None. (None, reason) when the
    test cannot run.
    """
    present = [a for a, g in zip(ALPHAS, _groups(scores), strict=True) if len(g)]
    if len(present) < 2:
        return None, f"{NOT_ENOUGH}: answers at {len(present)} α (at least 2 needed)"
    if scores["score"].nunique() < 2:
        return None, f"{NOT_ENOUGH}: every answer is the same (the ranks do not differ)"
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        try:
            table = sp.posthoc_conover(scores, val_col="score", group_col="alpha", p_adjust="holm")
        except (RuntimeWarning, ValueError, ZeroDivisionError) as exc:
            return None, f"{NOT_ENOUGH}: the post-hoc test is undefined here ({exc})"
    table = table.reindex(index=list(ALPHAS), columns=list(ALPHAS))
    return [[num(v) for v in row] for row in table.to_numpy(float)], None


def rq2(soa: pd.DataFrame) -> Result:
    """Per SoA item, by the rated trial's α: n, mean, median; Kruskal–Wallis; Conover–Holm.

    ``soa``: one row per answered item (``item``, ``score``, ``alpha``); the
    ``intended`` scores are already reverse-coded (6 − raw) in the export.
    """
    items: dict[str, Any] = {}
    by_alpha_rows = []
    tables: dict[str, pd.DataFrame] = {}
    for item in SOA_ITEMS:
        scores = soa.loc[soa["item"] == item, ["alpha", "score"]].astype(float)
        by_alpha = []
        for a in ALPHAS:
            s = scores.loc[scores["alpha"] == a, "score"]
            row = {"alpha": a, "n": len(s), "mean": num(s.mean()), "median": num(s.median())}
            by_alpha.append(row)
            by_alpha_rows.append({"item": item, **row})
        conover, conover_reason = conover_holm(scores)
        entry: dict[str, Any] = {
            "by_alpha": by_alpha,
            "kruskal": kruskal(scores),
            "conover_holm": conover,
        }
        if conover_reason:
            entry["conover_holm_reason"] = conover_reason
        items[item] = entry
        if conover is not None:
            tables[f"rq2_conover_holm_{item}"] = pd.DataFrame(
                conover, index=pd.Index(ALPHAS, name="alpha"), columns=list(ALPHAS)
            )
    tables["rq2_by_alpha"] = pd.DataFrame(by_alpha_rows)
    return {"items": items}, tables


# -- RQ3, RQ4 -------------------------------------------------------------------------------


def pearson(x: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray) -> dict[str, Any]:
    """Pearson's r between x and y: r, p, df (n − 2), n; a reason when it cannot run."""
    xa, ya = np.asarray(x, float), np.asarray(y, float)
    keep = np.isfinite(xa) & np.isfinite(ya)
    xa, ya = xa[keep], ya[keep]
    n = int(xa.size)
    out: dict[str, Any] = {"pearson_r": None, "p": None, "df": None, "n": n}
    if n < 3:
        out["reason"] = f"{NOT_ENOUGH}: {n} data points (at least 3 needed)"
        return out
    if np.ptp(xa) == 0 or np.ptp(ya) == 0:
        out["reason"] = f"{NOT_ENOUGH}: one of the variables is constant (r is undefined)"
        return out
    res = stats.pearsonr(xa, ya)
    out.update(pearson_r=num(res.statistic), p=num(res.pvalue), df=n - 2)
    return out


def _points_result(
    points: pd.DataFrame, column: str, missing: str | None, name: str, x_first: bool
) -> Result:
    cols = ["session_id", "participant_code", "round", "alpha", "soa_mean"]
    if missing is not None:
        out: dict[str, Any] = {
            "pearson_r": None,
            "p": None,
            "df": None,
            "n": 0,
            "reason": f"{NOT_ENOUGH}: {missing}",
        }
        return out, {}
    table = points[[*cols, column]].copy()
    x, y = (table["soa_mean"], table[column]) if x_first else (table[column], table["soa_mean"])
    out = pearson(x, y)
    out["measure"] = column
    return out, {name: table}


def rq3(points: pd.DataFrame, missing: str | None) -> Result:
    """Per participant and round: mean SoA (4 items) against the rated trial's trajectory length.

    The trajectory is the participant's own: ``path_length_to_grasp_m`` (until the
    grasp button; the robot's approach and lift excluded). ``missing`` names the
    column when the export lacks it (then no result).
    """
    return _points_result(points, "path_length_to_grasp_m", missing, "rq3_points", True)


def rq4(points: pd.DataFrame) -> Result:
    """Per participant and round: the rated trial's mean θd against the mean SoA."""
    return _points_result(points, "theta_d_mean_rad", None, "rq4_points", True)


# -- RQ5, RQ6 -------------------------------------------------------------------------------


def rq5(preference: pd.DataFrame) -> Result:
    """The preference trials' mean α: histogram (bins of 0.1, proportions) and three shares."""
    alpha_mean = preference["alpha_mean"].astype(float)
    missing = int(alpha_mean.isna().sum())
    values = alpha_mean.dropna().to_numpy()
    n = int(values.size)
    counts, edges = np.histogram(values, bins=ALPHA_BINS)
    out: dict[str, Any] = {
        "trials": n,
        "mean_alpha_hist": {
            "bins": [round(float(e), 12) for e in edges],
            "proportions": [float(c) / n for c in counts] if n else None,
        },
        "share_near_half": share(np.abs(values - 0.5) <= NEAR_HALF + THRESHOLD_TOL, n),
        "share_near_one": share(values >= NEAR_ONE - THRESHOLD_TOL, n),
        "share_at_zero": share(values == 0.0, n),
    }
    if missing:
        out["trials_without_alpha_mean"] = missing
    if not n:
        out["reason"] = f"{NOT_ENOUGH}: no accepted preference trial"
    table = pd.DataFrame(
        {
            "bin_low": edges[:-1],
            "bin_high": edges[1:],
            "trials": counts,
            "proportion": counts / n if n else np.nan,
        }
    )
    return out, {"rq5_mean_alpha_hist": table}


def rq6(preference: pd.DataFrame) -> Result:
    """The preference trials' α changes: std exactly 0, std ≥ 0.1, changes per trial."""
    std = preference["alpha_std"].astype(float)
    changes = preference["alpha_changes"].astype(float)
    keep = std.notna() & changes.notna()
    std, changes = std[keep], changes[keep]
    n = int(keep.sum())
    hist = {
        "0": int((changes == 0).sum()),
        "1": int((changes == 1).sum()),
        "2+": int((changes >= 2).sum()),
    }
    out: dict[str, Any] = {
        "trials": n,
        "share_std_zero": share(std == 0.0, n),
        "share_perceptible_change": share(std >= PERCEPTIBLE_STD - THRESHOLD_TOL, n),
        "changes_per_trial_hist": hist,
    }
    if "alpha_perceptible_change" in preference.columns:
        flag = pd.to_numeric(preference.loc[keep, "alpha_perceptible_change"], errors="coerce")
        out["share_range_perceptible"] = share(flag == 1, n)
    if not n:
        out["reason"] = f"{NOT_ENOUGH}: no accepted preference trial"
    table = preference.loc[
        keep,
        [
            c
            for c in ("id", "participant_code", "step", "alpha_mean", "alpha_std", "alpha_changes")
            if c in preference.columns
        ],
    ]
    return out, {"rq6_trials": table}
