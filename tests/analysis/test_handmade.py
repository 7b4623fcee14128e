"""The analysis of a small hand-made export, against numbers worked out by hand.

The data are in ``tests/analysis/_handmade.py`` (its docstring lists them).
"""

from __future__ import annotations

import json
import math

import pytest

from backend.analysis.run import analyze_export
from tests.analysis._handmade import write_export


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    root = tmp_path_factory.mktemp("handmade")
    export = write_export(root / "export")
    out = root / "report"
    res = analyze_export(export, out)
    return res, out


def test_rq1_shares_per_delta(results):
    res, _ = results
    by = {r["delta"]: r for r in res["rq1"]["by_delta"]}
    assert [r["delta"] for r in res["rq1"]["by_delta"]] == [0.0, 0.1, 0.2, 0.3, 0.4]
    # Δ 0: P1 equal (right), P2 first (wrong trial), P3 equal (right): 2/3, 1/3, 0.
    assert by[0.0]["n"] == 3
    assert by[0.0]["correct"] == pytest.approx(2 / 3)
    assert by[0.0]["wrong"] == pytest.approx(1 / 3)
    assert by[0.0]["equal_wrong"] == 0.0
    # Δ 0.2: P1 second (right), P2 equal (wrongly equal), P3 first (wrong trial): 1/3 each.
    assert by[0.2]["n"] == 3
    for key in ("correct", "wrong", "equal_wrong"):
        assert by[0.2][key] == pytest.approx(1 / 3), key
    # No answers at Δ 0.1: n 0, no shares.
    assert by[0.1] == {"delta": 0.1, "n": 0, "correct": None, "wrong": None, "equal_wrong": None}


def test_rq2_kruskal_and_conover_holm_by_hand(results):
    res, _ = results
    obey = res["rq2"]["items"]["obey"]
    # Groups: α 0 {5, 4}, α 0.5 {3}, α 1 {2, 1}; no ties, ranks = values.
    assert [(r["alpha"], r["n"], r["mean"], r["median"]) for r in obey["by_alpha"]] == [
        (0.0, 2, 4.5, 4.5),
        (0.25, 0, None, None),
        (0.5, 1, 3.0, 3.0),
        (0.75, 0, None, None),
        (1.0, 2, 1.5, 1.5),
    ]
    # H = 12/(N(N+1)) Σ R²/n − 3(N+1) = 12/30 · (9²/2 + 3²/1 + 3²/2) − 18 = 0.4 · 54 − 18 = 3.6;
    # df = 3 groups − 1 = 2; p = P(χ²₂ > 3.6) = exp(−3.6/2).
    k = obey["kruskal"]
    assert (k["df"], k["N"]) == (2, 5)
    assert k["H"] == pytest.approx(3.6)
    assert k["p"] == pytest.approx(math.exp(-1.8))
    # Conover–Iman: S² = N(N+1)/12 = 2.5 (no ties); the pooled variance factor
    # S² (N−1−H)/(N−k) = 2.5 · 0.4 / 2 = 0.5. Mean ranks 4.5, 3, 1.5.
    # t(0, 0.5) = 1.5 / √(0.5 (1/2 + 1)) = √3; t(0, 1) = 3 / √(0.5 (1/2 + 1/2)) = 3√2;
    # t(0.5, 1) = √3. With 2 df the two-sided p is 1 − t/√(2 + t²):
    # p(√3) = 1 − √(3/5), p(3√2) = 1 − √(18/20).
    p_mid = 1 - math.sqrt(3 / 5)
    p_far = 1 - math.sqrt(18 / 20)
    # Holm over 3 p: p_far·3, then the two p_mid ·2 and ·1, kept monotone: both p_mid·2.
    table = obey["conover_holm"]
    assert len(table) == 5 and all(len(row) == 5 for row in table)
    assert table[0][4] == pytest.approx(3 * p_far)
    assert table[0][2] == pytest.approx(2 * p_mid)
    assert table[2][4] == pytest.approx(2 * p_mid)
    assert table[0][0] == pytest.approx(1.0)
    # α 0.25 and 0.75 have no answers: their rows and columns are null.
    assert table[1] == [None] * 5 and all(row[3] is None for row in table)
    # intended is scored like obey (reverse-coded in the export), movement equals obey.
    for item in ("intended", "movement"):
        assert res["rq2"]["items"][item]["kruskal"]["H"] == pytest.approx(3.6)


def test_an_item_answered_the_same_everywhere_has_not_enough_data(results):
    res, out = results
    control = res["rq2"]["items"]["control"]
    assert control["kruskal"]["H"] is None and control["kruskal"]["p"] is None
    assert control["kruskal"]["N"] == 5
    assert control["kruskal"]["reason"].startswith("not enough data")
    assert control["conover_holm"] is None
    assert control["conover_holm_reason"].startswith("not enough data")
    html = (out / "report.html").read_text(encoding="utf-8")
    assert "Kruskal–Wallis: not enough data" in html


def test_rq3_and_rq4_pearson_by_hand(results):
    res, _ = results
    # Mean SoA = (3·obey + 3)/4 (control is 3, the other three equal obey): linear in obey,
    # so r is r(obey, y). obey 5, 1, 4, 3, 2 (deviations 2, −2, 1, 0, −1; Σ² = 10);
    # path 0.6, 0.2, 0.4, 0.5, 0.3 (deviations .2, −.2, 0, .1, −.1; Σ² = 0.1);
    # Σ products = 0.4 + 0.4 + 0 + 0 + 0.1 = 0.9; r = 0.9 / √(10 · 0.1) = 0.9.
    # t = r √df / √(1 − r²) with df = 3; for 3 df the two-sided p is
    # 1 − (2/π)(θ + sin θ cos θ), θ = atan(t/√3) = atan(0.9/√0.19).
    theta = math.atan(0.9 / math.sqrt(0.19))
    p = 1 - (2 / math.pi) * (theta + math.sin(theta) * math.cos(theta))
    assert res["rq3"]["df"] == 3 and res["rq3"]["n"] == 5
    assert res["rq3"]["pearson_r"] == pytest.approx(0.9)
    assert res["rq3"]["p"] == pytest.approx(p)
    # θd 0.1, 0.5, 0.3, 0.2, 0.4 = 0.7 − path: r(obey, θd) = −r(obey, path) = −0.9, same p.
    assert res["rq4"]["pearson_r"] == pytest.approx(-0.9)
    assert res["rq4"]["p"] == pytest.approx(p)
    assert res["rq4"]["df"] == 3


def test_rq5_histogram_and_shares_by_hand(results):
    res, _ = results
    r5 = res["rq5"]
    # Accepted: 0.5, 0.5, 1.0, 0.0, 0.55 (the re-run's earlier attempt and the trial
    # never accepted are left out).
    assert r5["trials"] == 5
    assert r5["mean_alpha_hist"]["bins"] == [i / 10 for i in range(11)]
    # [0, .1): 0.0; [.5, .6): 0.5, 0.5, 0.55; [.9, 1]: 1.0 (the last bin holds 1).
    assert r5["mean_alpha_hist"]["proportions"] == pytest.approx(
        [0.2, 0, 0, 0, 0, 0.6, 0, 0, 0, 0.2]
    )
    assert r5["share_near_half"] == pytest.approx(3 / 5)  # 0.55 is within 0.05 of 0.5
    assert r5["share_near_one"] == pytest.approx(1 / 5)
    assert r5["share_at_zero"] == pytest.approx(1 / 5)


def test_rq6_by_hand(results):
    res, _ = results
    r6 = res["rq6"]
    # std 0, 0, 0, 0, 0.15: 4/5 exactly 0, 1/5 at least 0.1; changes 0, 0, 1, 1, 2.
    assert r6["share_std_zero"] == pytest.approx(4 / 5)
    assert r6["share_perceptible_change"] == pytest.approx(1 / 5)
    assert r6["changes_per_trial_hist"] == {"0": 2, "1": 2, "2+": 1}


def test_what_was_used(results):
    res, out = results
    used = res["what_was_used"]
    assert res["participants"] == 3
    assert used["sessions"] == {"complete": 2, "incomplete": 1}
    assert used["trials"]["left_out"] == {"interrupted": 1, "not accepted": 1, "re-run": 1}
    assert used["perception_rounds"] == {"in_export": 6, "answered": 6, "not_answered": 0}
    assert used["soa_rounds"]["used"] == 5
    assert used["n"] == {
        "rq1": 6,
        "rq2": {"obey": 5, "control": 5, "intended": 5, "movement": 5},
        "rq3": 5,
        "rq4": 5,
        "rq5": 5,
        "rq6": 5,
    }
    left = (out / "tables" / "trials_left_out.csv").read_text().splitlines()
    assert left[0].startswith("id,") and left[0].endswith(",reason")
    reasons = {line.split(",")[0]: line.split(",")[-1] for line in left[1:]}
    assert reasons == {"304": "interrupted", "505": "re-run", "507": "not accepted"}


def test_the_outputs_are_written(results):
    res, out = results
    assert json.loads((out / "results.json").read_text(encoding="utf-8")) == res
    for name in ("rq1_perception", "rq2_soa", "rq3_soa_path", "rq4_theta_soa"):
        assert (out / "figures" / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert b"<svg" in (out / "figures" / f"{name}.svg").read_bytes()[:1000]
    html = (out / "report.html").read_text(encoding="utf-8")
    assert html.count("data:image/png;base64,") == len(list((out / "figures").glob("*.png")))
    assert 'src="http' not in html and "<link" not in html  # readable offline
    assert "H(2, N=5) = 3.60" in html
    assert "r(3) = 0.90" in html


def test_rq3_without_the_grasp_path_column_names_it(tmp_path):
    export = write_export(tmp_path / "export", with_grasp_path=False)
    res = analyze_export(export, tmp_path / "report")
    assert res["rq3"]["pearson_r"] is None
    assert "path_length_to_grasp_m" in res["rq3"]["reason"]
    assert res["rq4"]["pearson_r"] == pytest.approx(-0.9)  # the rest still runs
    assert "path_length_to_grasp_m" in (tmp_path / "report" / "report.html").read_text()
