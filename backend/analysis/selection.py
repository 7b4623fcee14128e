"""Which trials, rounds and answers the analyses use, and why the others are left out.

The rules (the same as the export's perception.csv):

- A study trial is *accepted* for its plan step when the experimenter confirmed
  it (``success_confirmed`` set); of several accepted attempts of one step the
  newest (highest ``attempt``, then highest ``id``) counts.
- Every other trial of an analysed step is left out, with the reason:
  ``interrupted`` (status interrupted: a crash or a stop), ``re-run`` (another
  attempt of the step was accepted), ``not accepted`` (never confirmed, and no
  attempt of the step was).
- The perception test (RQ1–RQ4) uses each session's answered rounds; RQ2–RQ4
  use the SoA answers about the round's second trial when that trial was
  accepted and ran at one of the paper's five α (``ALPHAS``).
- The preference study (RQ5, RQ6) uses the accepted recorded trials
  (``phase`` preference, ``data_collection`` set).

Trials of the other phases (training) and trials outside a session are not
analysed; they are counted, not listed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Final

import pandas as pd

from backend.analysis.load import Export

#: The second trial's α in the perception test (the groups of RQ2–RQ4), in order.
ALPHAS: Final[tuple[float, ...]] = (0.0, 0.25, 0.5, 0.75, 1.0)
#: The perception test's Δ values (RQ1), in order.
DELTAS: Final[tuple[float, ...]] = (0.0, 0.1, 0.2, 0.3, 0.4)
#: The SoA items (survey_responses.csv item of instrument soa), in the paper's order.
SOA_ITEMS: Final[tuple[str, ...]] = ("obey", "control", "intended", "movement")
#: The phases the analyses read.
ANALYSED_PHASES: Final = ("perception", "preference")
#: α and Δ are grouped after rounding to this many decimals (they are plan values).
GROUP_DECIMALS: Final = 6


@dataclass
class Selection:
    """The data each analysis uses, and what was left out.

    - ``perception``: answered rounds (perception.csv rows), ``delta`` rounded.
    - ``soa``: SoA answers about accepted second trials (long: one row per item),
      with the trial's ``alpha``.
    - ``soa_points``: one row per (session, round) with all four items answered:
      ``soa_mean``, ``alpha``, the rated trial's measures.
    - ``preference``: the accepted recorded preference trials under the paper's
      arbitration (no agency cap; every trial of an export without ``alpha_cap``).
    - ``preference_conditions``: those under another assistance, by condition label
      (``agency_cap, theta_max 20°``): each is reported as its own condition.
    - ``left_out``: analysed-phase trials not used, with ``reason``.
    - ``usage``: the "what was used" summary (JSON-ready).
    """

    perception: pd.DataFrame
    soa: pd.DataFrame
    soa_points: pd.DataFrame
    preference: pd.DataFrame
    preference_conditions: dict[str, pd.DataFrame]
    left_out: pd.DataFrame
    usage: dict[str, Any]


#: The condition label of the paper's arbitration.
PAPER_CONDITION: Final = "paper"


def assistance_condition(trials: pd.DataFrame) -> pd.Series:
    """Each trial's assistance condition: ``paper``, or ``agency_cap, theta_max N°``."""
    if "alpha_cap" not in trials.columns:
        return pd.Series(PAPER_CONDITION, index=trials.index, dtype=object)
    cap = trials["alpha_cap"].astype(object).where(trials["alpha_cap"].notna(), "none")
    cap = cap.astype(str).replace("", "none")
    theta = (
        pd.to_numeric(trials["theta_max_rad"], errors="coerce")
        if "theta_max_rad" in trials.columns
        else pd.Series(math.nan, index=trials.index)
    )
    labels = [
        PAPER_CONDITION
        if c == "none"
        else (f"{c}, theta_max {math.degrees(th):.4g}°" if math.isfinite(th) else c)
        for c, th in zip(cap, theta.astype(float), strict=True)
    ]
    return pd.Series(labels, index=trials.index, dtype=object)


def _flag(series: pd.Series) -> pd.Series:
    """A 1/0/empty column as booleans (empty -> False)."""
    return pd.to_numeric(series, errors="coerce").fillna(0).astype(int).astype(bool)


def accepted_trials(trials: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(accepted, left out) among the study trials of the analysed phases.

    ``left out`` has the trial's columns and ``reason`` (see the module docstring).
    """
    study = trials[trials["session_id"].notna() & trials["phase"].isin(ANALYSED_PHASES)].copy()
    study["_attempt"] = pd.to_numeric(study["attempt"], errors="coerce").fillna(0)
    confirmed = study[study["success_confirmed"].notna()]
    newest = confirmed.sort_values(["session_id", "step", "_attempt", "id"]).drop_duplicates(
        ["session_id", "step"], keep="last"
    )
    accepted_ids = set(newest["id"])
    steps_accepted = set(zip(newest["session_id"], newest["step"], strict=True))
    rest = study[~study["id"].isin(accepted_ids)].copy()
    has_accepted = [
        (s, st) in steps_accepted for s, st in zip(rest["session_id"], rest["step"], strict=True)
    ]
    rest["reason"] = "not accepted"
    rest.loc[has_accepted, "reason"] = "re-run"
    rest.loc[rest["status"] == "interrupted", "reason"] = "interrupted"
    accepted = study[study["id"].isin(accepted_ids)].drop(columns="_attempt")
    return accepted, rest.drop(columns="_attempt").sort_values("id")


def select(export: Export) -> Selection:
    """What each analysis uses from ``export`` (see the module docstring)."""
    trials = export["trials"]
    accepted, left_out = accepted_trials(trials)
    by_id = accepted.set_index("id")

    perception_all = export["perception"].copy()
    answered = perception_all[perception_all["answer"].notna()].copy()
    answered["delta"] = answered["delta"].round(GROUP_DECIMALS)

    responses = export["survey_responses"]
    soa = responses[(responses["instrument"] == "soa") & responses["item"].isin(SOA_ITEMS)].copy()
    soa = soa[soa["score"].notna()]
    n_soa_rounds = soa.groupby(["session_id", "round"]).ngroups
    rated_accepted = soa["trial_id"].isin(by_id.index)
    soa_unaccepted = soa[~rated_accepted].groupby(["session_id", "round"]).ngroups
    soa = soa[rated_accepted].copy()
    soa["alpha"] = soa["trial_id"].map(by_id["alpha_initial"]).round(GROUP_DECIMALS)
    on_plan = soa["alpha"].isin(ALPHAS)
    soa_off_plan = soa[~on_plan].groupby(["session_id", "round"]).ngroups
    soa = soa[on_plan].copy()

    keys = ["session_id", "participant_code", "round", "trial_id", "alpha"]
    wide = (
        soa.pivot_table(index=keys, columns="item", values="score", aggfunc="first")
        .reindex(columns=list(SOA_ITEMS))
        .reset_index()
    )
    if wide.empty:  # no answers at all: the columns still, for the tables
        wide = pd.DataFrame(columns=[*keys, *SOA_ITEMS], dtype=float)
    complete = wide[list(SOA_ITEMS)].notna().sum(axis=1) == len(SOA_ITEMS)
    incomplete_rounds = int((~complete).sum())
    points = wide[complete].copy()
    points["soa_mean"] = points[list(SOA_ITEMS)].mean(axis=1)
    for column in ("path_length_to_grasp_m", "path_length_m", "theta_d_mean_rad"):
        if column in by_id.columns:
            points[column] = points["trial_id"].map(by_id[column])
    points = points.sort_values(["session_id", "round"]).reset_index(drop=True)

    recorded = accepted[
        (accepted["phase"] == "preference") & _flag(accepted["data_collection"])
    ].sort_values("id")
    condition = assistance_condition(recorded)
    preference = recorded[condition == PAPER_CONDITION]
    preference_conditions = {
        str(label): recorded[condition == label]
        for label in sorted(set(condition) - {PAPER_CONDITION})
    }

    sessions = export["sessions"]
    used_codes = (
        set(answered["participant_code"].dropna())
        | set(soa["participant_code"].dropna())
        | set(recorded["participant_code"].dropna())
    )
    reasons = left_out["reason"].value_counts()
    usage: dict[str, Any] = {
        "participants_enrolled": len(export["participants"]),
        "participants_with_data": len(used_codes),
        "sessions": {
            "complete": int((sessions["status"] == "completed").sum()),
            "incomplete": int((sessions["status"] != "completed").sum()),
        },
        "trials": {
            "in_export": len(trials),
            "outside_sessions": int(trials["session_id"].isna().sum()),
            "not_analysed_phases": int(
                (trials["session_id"].notna() & ~trials["phase"].isin(ANALYSED_PHASES)).sum()
            ),
            "accepted_analysed": len(accepted),
            "left_out": {
                r: int(reasons.get(r, 0)) for r in ("interrupted", "not accepted", "re-run")
            },
        },
        "perception_rounds": {
            "in_export": len(perception_all),
            "answered": len(answered),
            "not_answered": len(perception_all) - len(answered),
        },
        "soa_rounds": {
            "answered": int(n_soa_rounds),
            "rated_trial_not_accepted": int(soa_unaccepted),
            "alpha_not_in_plan_set": int(soa_off_plan),
            "items_missing": incomplete_rounds,
            "used": len(points),
        },
        "preference_trials": len(preference),
        "preference_trials_other_conditions": {
            label: len(df) for label, df in preference_conditions.items()
        },
    }
    return Selection(
        perception=answered,
        soa=soa,
        soa_points=points,
        preference=preference,
        preference_conditions=preference_conditions,
        left_out=left_out,
        usage=usage,
    )
