"""The report's figures, with matplotlib (Agg, headless; no pyplot, so safe on a server thread).

Each function takes the tables ``backend.analysis.rq`` computed and returns a
``matplotlib.figure.Figure`` whose bars and markers are exactly those values
(the tests read them back). ``save`` writes a figure as PNG and SVG.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Final

import matplotlib as mpl

mpl.use("Agg")

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from backend.analysis.selection import ALPHAS, SOA_ITEMS

#: The paper's colours: right (purple), wrong trial (orange), wrongly "equal" (grey).
RIGHT, WRONG, EQUAL = "#6a3d9a", "#ff7f00", "#9e9e9e"
#: One marker per α in the scatters (RQ3, RQ4), in ``ALPHAS`` order.
MARKERS: Final = ("o", "s", "^", "D", "v")
ITEM_TITLES: Final = {
    "obey": "Obey",
    "control": "Control",
    "intended": "Intended (reverse-coded)",
    "movement": "Movement",
}
_BAR_WIDTH: Final = 0.035


def rq1_figure(by_delta: pd.DataFrame) -> Figure:
    """Per Δ, two bars: share right (left bar); wrong trial + wrongly "equal" (right, stacked)."""
    fig = Figure(figsize=(6.0, 3.9), layout="constrained")
    ax = fig.add_subplot()
    d = by_delta["delta"].to_numpy(float)
    correct = by_delta["correct"].astype(float).fillna(0).to_numpy()
    wrong = by_delta["wrong"].astype(float).fillna(0).to_numpy()
    equal = by_delta["equal_wrong"].astype(float).fillna(0).to_numpy()
    ax.bar(d - _BAR_WIDTH / 2, correct, _BAR_WIDTH, color=RIGHT, label="right")
    ax.bar(d + _BAR_WIDTH / 2, wrong, _BAR_WIDTH, color=WRONG, label="wrong trial")
    ax.bar(
        d + _BAR_WIDTH / 2,
        equal,
        _BAR_WIDTH,
        bottom=wrong,
        color=EQUAL,
        label='wrongly "equal"',
    )
    for x, n in zip(d, by_delta["n"], strict=True):
        ax.annotate(f"n={n}", (x, 1.02), ha="center", fontsize=7)
    ax.set_xticks(d, [f"{x:.1f}" for x in d])
    ax.set_ylim(0, 1.1)
    ax.set_xlabel("Δ (difference in α within the round)")
    ax.set_ylabel("proportion of rounds")
    ax.set_title("RQ1: perceiving a difference in α")
    fig.legend(fontsize=7, loc="outside lower center", ncols=3)
    return fig


def rq2_figure(by_alpha: pd.DataFrame) -> Figure:
    """One panel per SoA item: the mean score (1–5) at each α, n above each bar."""
    fig = Figure(figsize=(8.0, 5.2), layout="constrained")
    axes = fig.subplots(2, 2, sharey=True).ravel()
    labels = [f"{a:g}" for a in ALPHAS]
    for ax, item in zip(axes, SOA_ITEMS, strict=True):
        d = by_alpha[by_alpha["item"] == item]
        means = d["mean"].astype(float).fillna(0).to_numpy()
        ax.bar(labels, means, color=RIGHT, label=f"mean {item}")
        for i, n in enumerate(d["n"]):
            ax.annotate(f"n={n}", (i, 5.05), ha="center", fontsize=7)
        ax.set_ylim(0, 5.5)
        ax.set_title(ITEM_TITLES[item], fontsize=9)
        ax.set_xlabel("α of the rated trial")
    axes[0].set_ylabel("mean score (1–5)")
    axes[2].set_ylabel("mean score (1–5)")
    fig.suptitle("RQ2: sense of agency by α")
    return fig


def _scatter(points: pd.DataFrame, y: str, ylabel: str, title: str, scale: float) -> Figure:
    fig = Figure(figsize=(5.6, 4.0), layout="constrained")
    ax = fig.add_subplot()
    for a, marker in zip(ALPHAS, MARKERS, strict=True):
        d = points[points["alpha"] == a]
        ax.scatter(
            d["soa_mean"].to_numpy(float),
            d[y].to_numpy(float) * scale,
            marker=marker,
            label=f"α = {a:g}",
            alpha=0.75,
        )
    ax.set_xlabel("mean sense of agency score (4 items, 1–5)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=7)
    return fig


def rq3_figure(points: pd.DataFrame) -> Figure:
    """Trajectory length (m, until the grasp button) against the mean SoA, a marker per α."""
    return _scatter(
        points,
        "path_length_to_grasp_m",
        "trajectory length until the grasp (m)",
        "RQ3: sense of agency and trajectory length",
        1.0,
    )


def rq4_figure(points: pd.DataFrame) -> Figure:
    """Mean θd (plotted in degrees) against the mean SoA, a marker per α."""
    return _scatter(
        points,
        "theta_d_mean_rad",
        "mean disagreement θd (°)",
        "RQ4: disagreement and sense of agency",
        float(np.degrees(1.0)),
    )


def rq5_figure(hist: pd.DataFrame, trials: int) -> Figure:
    """The histogram of the preference trials' mean α: proportion of trials per 0.1 bin."""
    fig = Figure(figsize=(5.6, 3.6), layout="constrained")
    ax = fig.add_subplot()
    low, high = hist["bin_low"].to_numpy(float), hist["bin_high"].to_numpy(float)
    ax.bar(
        low,
        hist["proportion"].astype(float).fillna(0).to_numpy(),
        width=high - low,
        align="edge",
        color=RIGHT,
        edgecolor="white",
        label="proportion",
    )
    ax.set_xlim(0, 1)
    ax.set_xlabel("mean α of the trial")
    ax.set_ylabel("proportion of trials")
    ax.set_title(f"RQ5: preferred α ({trials} trials)")
    return fig


def rq6_figure(hist: dict[str, int]) -> Figure:
    """Trials with 0, 1 and 2 or more α changes (as a person makes them)."""
    fig = Figure(figsize=(4.4, 3.4), layout="constrained")
    ax = fig.add_subplot()
    ax.bar(list(hist), list(hist.values()), color=RIGHT, label="trials")
    ax.set_xlabel("α changes in the trial")
    ax.set_ylabel("trials")
    ax.set_title("RQ6: changes of α per trial")
    return fig


def bar_heights(fig: Figure, label: str) -> list[float]:
    """The heights of the bars labelled ``label`` (for checks against the data)."""
    return [
        float(p.get_height())
        for ax in fig.axes
        for c in ax.containers
        if c.get_label() == label
        for p in c
    ]


def scatter_points(fig: Figure) -> dict[str, np.ndarray]:
    """The (x, y) of each scatter's markers by its label, e.g. ``"α = 0.25"``."""
    return {
        str(c.get_label()): np.asarray(c.get_offsets(), float)
        for ax in fig.axes
        for c in ax.collections
    }


def png_bytes(fig: Figure, dpi: int = 110) -> bytes:
    """The figure as PNG."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def save(fig: Figure, folder: Path, name: str) -> dict[str, Path]:
    """Write ``name.png`` and ``name.svg`` into ``folder``; their paths."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = {"png": folder / f"{name}.png", "svg": folder / f"{name}.svg"}
    paths["png"].write_bytes(png_bytes(fig))
    fig.savefig(paths["svg"], format="svg", metadata={"Date": None})
    return paths
