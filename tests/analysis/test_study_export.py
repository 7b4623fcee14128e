"""From a real database to the report: a synthetic study stored, exported, analysed.

Every statistic is checked against scipy / scikit-posthocs / numpy called
directly on data read from the exported CSV files with the ``csv`` module
(not through the analysis' own loading and selection), and every figure's
bars and markers against the same data.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import scikit_posthocs as sp
from scipy import stats

from backend.analysis import figures as fig
from backend.analysis.run import analyze_export
from backend.analysis.synthetic import build_synthetic_study
from backend.cli import main
from backend.export.csv import export_study
from backend.storage.db import make_engine, upgrade

ALPHAS = [0.0, 0.25, 0.5, 0.75, 1.0]
ITEMS = ["obey", "control", "intended", "movement"]


def _read(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _engine(path: Path):
    engine = make_engine(f"sqlite:///{path}")
    upgrade(engine)
    return engine


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    root = tmp_path_factory.mktemp("study")
    engine = _engine(root / "soalab.db")
    try:
        built = build_synthetic_study(engine, participants=8, seed=5, interrupt_p=0.05)
        export_study(engine, root / "export")
    finally:
        engine.dispose()
    results = analyze_export(root / "export", root / "report", label="synthetic data")
    return built, root / "export", root / "report", results


@pytest.fixture(scope="module")
def direct(study):
    """The data of each analysis, read from the CSV files directly."""
    _, export, _, _ = study
    trials = {r["id"]: r for r in _read(export / "trials.csv")}
    accepted = {i: t for i, t in trials.items() if t["success_confirmed"] != ""}
    soa = [
        r
        for r in _read(export / "survey_responses.csv")
        if r["instrument"] == "soa" and r["trial_id"] in accepted
    ]
    scores = pd.DataFrame(
        {
            "item": [r["item"] for r in soa],
            "score": [float(r["score"]) for r in soa],
            "alpha": [float(accepted[r["trial_id"]]["alpha_initial"]) for r in soa],
            "key": [(r["session_id"], r["round"]) for r in soa],
            "trial": [r["trial_id"] for r in soa],
        }
    )
    by_round = scores.groupby("key").agg(soa_mean=("score", "mean"), trial=("trial", "first"))
    by_round["path"] = [float(accepted[t]["path_length_to_grasp_m"]) for t in by_round["trial"]]
    by_round["theta"] = [float(accepted[t]["theta_d_mean_rad"]) for t in by_round["trial"]]
    by_round["alpha"] = [float(accepted[t]["alpha_initial"]) for t in by_round["trial"]]
    preference = [
        t for t in accepted.values() if t["phase"] == "preference" and t["data_collection"] == "1"
    ]
    perception = [r for r in _read(export / "perception.csv") if r["answer"]]
    return {
        "scores": scores,
        "points": by_round,
        "preference": preference,
        "perception": perception,
    }


def test_the_study_went_through_the_real_export(study):
    built, export, _, results = study
    assert built.participants == 8 and built.interrupted > 0
    assert results["participants"] == 8
    assert results["what_was_used"]["trials"]["left_out"]["interrupted"] == built.interrupted
    assert results["what_was_used"]["sessions"] == {"complete": 7, "incomplete": 1}
    assert results["meta"]["codebook_version"] == 1
    assert (export / "samples.csv").exists()  # exported, and never read


def test_kruskal_and_conover_equal_the_libraries(study, direct):
    *_, results = study
    scores = direct["scores"]
    for item in ITEMS:
        s = scores[scores["item"] == item]
        groups = [s.loc[s["alpha"] == a, "score"].to_numpy() for a in ALPHAS]
        want = stats.kruskal(*groups)
        got = results["rq2"]["items"][item]
        assert got["kruskal"]["H"] == pytest.approx(want.statistic, rel=1e-12)
        assert got["kruskal"]["p"] == pytest.approx(want.pvalue, rel=1e-9)
        assert (got["kruskal"]["df"], got["kruskal"]["N"]) == (4, len(s))
        table = sp.posthoc_conover(s, val_col="score", group_col="alpha", p_adjust="holm")
        np.testing.assert_allclose(
            np.array(got["conover_holm"], float), table.loc[ALPHAS, ALPHAS].to_numpy(), rtol=1e-9
        )
        for row, a in zip(got["by_alpha"], ALPHAS, strict=True):
            g = s.loc[s["alpha"] == a, "score"]
            assert (row["n"], row["mean"], row["median"]) == (
                len(g),
                pytest.approx(g.mean()),
                pytest.approx(g.median()),
            )


def test_pearson_equals_scipy(study, direct):
    *_, results = study
    pts = direct["points"]
    for key, column in (("rq3", "path"), ("rq4", "theta")):
        want = stats.pearsonr(pts["soa_mean"], pts[column])
        assert results[key]["pearson_r"] == pytest.approx(want.statistic, rel=1e-12)
        assert results[key]["p"] == pytest.approx(want.pvalue, rel=1e-9)
        assert results[key]["df"] == len(pts) - 2


def test_rq1_rq5_rq6_equal_counts_and_numpy(study, direct):
    *_, results = study
    for row in results["rq1"]["by_delta"]:
        rounds = [r for r in direct["perception"] if abs(float(r["delta"]) - row["delta"]) < 1e-9]
        assert row["n"] == len(rounds)
        if rounds:
            assert row["correct"] == pytest.approx(
                sum(r["correct"] == "1" for r in rounds) / len(rounds)
            )
    means = np.array([float(t["alpha_mean"]) for t in direct["preference"]])
    counts, _ = np.histogram(means, bins=np.linspace(0, 1, 11))
    r5 = results["rq5"]
    assert r5["trials"] == len(means)
    np.testing.assert_allclose(r5["mean_alpha_hist"]["proportions"], counts / len(means))
    stds = np.array([float(t["alpha_std"]) for t in direct["preference"]])
    assert results["rq6"]["share_std_zero"] == pytest.approx(np.mean(stds == 0))
    changes = [int(t["alpha_changes"]) for t in direct["preference"]]
    assert results["rq6"]["changes_per_trial_hist"] == {
        "0": changes.count(0),
        "1": changes.count(1),
        "2+": sum(c >= 2 for c in changes),
    }


def test_each_figure_shows_the_library_values(study, direct):
    _, _, report, results = study
    tables = {p.stem: pd.read_csv(p) for p in (report / "tables").glob("*.csv")}
    f1 = fig.rq1_figure(tables["rq1_by_delta"])
    assert fig.bar_heights(f1, "right") == pytest.approx(
        [r["correct"] or 0 for r in results["rq1"]["by_delta"]]
    )
    assert fig.bar_heights(f1, 'wrongly "equal"') == pytest.approx(
        [r["equal_wrong"] or 0 for r in results["rq1"]["by_delta"]]
    )
    f2 = fig.rq2_figure(tables["rq2_by_alpha"])
    scores = direct["scores"]
    for item in ITEMS:
        s = scores[scores["item"] == item]
        want = [s.loc[s["alpha"] == a, "score"].mean() for a in ALPHAS]
        assert fig.bar_heights(f2, f"mean {item}") == pytest.approx(want)
    means = np.array([float(t["alpha_mean"]) for t in direct["preference"]])
    counts, _ = np.histogram(means, bins=np.linspace(0, 1, 11))
    f5 = fig.rq5_figure(tables["rq5_mean_alpha_hist"], len(means))
    assert fig.bar_heights(f5, "proportion") == pytest.approx(counts / len(means))
    f6 = fig.rq6_figure(results["rq6"]["changes_per_trial_hist"])
    assert fig.bar_heights(f6, "trials") == list(
        map(float, results["rq6"]["changes_per_trial_hist"].values())
    )
    pts = direct["points"]
    for f, column, scale in (
        (fig.rq3_figure(tables["rq3_points"]), "path", 1.0),
        (fig.rq4_figure(tables["rq4_points"]), "theta", np.degrees(1.0)),
    ):
        shown = fig.scatter_points(f)
        for a in ALPHAS:
            p = pts[pts["alpha"] == a]
            want = np.column_stack([p["soa_mean"], p[column] * scale])
            got = shown[f"α = {a:g}"]
            assert sorted(map(tuple, got.round(12))) == sorted(map(tuple, want.round(12)))


def test_a_parquet_export_gives_the_same_results(study, tmp_path):
    from backend.export.parquet import export_study_parquet  # noqa: PLC0415

    _, export, _, results = study
    engine = make_engine(f"sqlite:///{export.parent / 'soalab.db'}")
    try:
        written = export_study_parquet(engine, tmp_path / "pq")
    finally:
        engine.dispose()
    assert "trials.parquet" in written.rows and not list((tmp_path / "pq").glob("*.csv"))
    got = analyze_export(tmp_path / "pq", tmp_path / "report")
    assert set(got["meta"]["formats"].values()) == {"parquet"}
    strip = lambda r: {k: v for k, v in r.items() if k != "meta"}  # noqa: E731
    assert strip(got) == strip(results)


def test_the_report_embeds_every_figure(study):
    _, _, report, results = study
    html = (report / "report.html").read_text(encoding="utf-8")
    assert "synthetic data" in html
    assert (
        html.count("data:image/png;base64,") == 6 == len(list((report / "figures").glob("*.svg")))
    )
    assert json.loads((report / "results.json").read_text()) == results


def test_an_empty_study_says_not_enough_data_and_still_reports(tmp_path):
    engine = _engine(tmp_path / "soalab.db")
    try:
        export_study(engine, tmp_path / "export")
    finally:
        engine.dispose()
    res = analyze_export(tmp_path / "export", tmp_path / "report")
    assert res["participants"] == 0
    assert res["rq1"]["reason"].startswith("not enough data")
    for item in ITEMS:
        assert res["rq2"]["items"][item]["kruskal"]["H"] is None
    for key in ("rq3", "rq4"):
        assert res[key]["pearson_r"] is None and res[key]["reason"].startswith("not enough data")
    assert res["rq5"]["mean_alpha_hist"]["proportions"] is None
    assert res["rq6"]["share_std_zero"] is None
    html = (tmp_path / "report" / "report.html").read_text(encoding="utf-8")
    assert html.count("not enough data") >= 8


def test_the_command_analyses_a_data_dir(tmp_path, capsys):
    engine = _engine(tmp_path / "soalab.db")
    try:
        build_synthetic_study(engine, participants=1, incomplete=1)
    finally:
        engine.dispose()
    assert main(["analyze", "--data-dir", str(tmp_path), "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["participants"] == 1
    assert res["meta"]["source"].startswith("sqlite:")
    # One incomplete session, stopped before the preference study: RQ5/RQ6 have no data,
    # RQ1 and RQ2 still run.
    assert res["rq5"]["reason"].startswith("not enough data")
    assert res["rq1"]["by_delta"][0]["n"] == 1
    assert (tmp_path / "analysis" / "report.html").exists()


def test_bench_analyze_reports_time_and_memory_of_a_run(tmp_path):
    from backend.analysis.bench import bench_analyze  # noqa: PLC0415

    figures = bench_analyze(participants=2, repeat=1, keep=tmp_path)
    assert (figures["participants"], figures["runs"], figures["participants_analysed"]) == (2, 1, 2)
    assert figures["trials"] > 31  # one complete session (31 trials) and one incomplete
    assert figures["wall_s_median"] > 0 and figures["peak_rss_mb_max"] > 20
    assert isinstance(figures["within_targets"], bool)  # the targets are printed, not asserted
    assert (tmp_path / "report" / "report.html").exists()
