"""The agency cap's preference trials are analysed as a condition of their own."""

from __future__ import annotations

import math

import pytest

from backend.analysis.run import analyze_export
from tests.analysis import _handmade
from tests.analysis._handmade import write_export


def test_agency_cap_trials_are_reported_apart_from_the_papers(tmp_path, monkeypatch):
    """P2's accepted preference trials (mean alpha 0.0 and 0.55) ran under the cap."""
    original = _handmade.trials

    def trials(with_grasp_path: bool = True):
        rows = original(with_grasp_path)
        for row in rows:
            if row["phase"] == "preference" and row["session_id"] == 12:
                row.update(alpha_cap="agency_cap", theta_max_rad=math.radians(20))
        return rows

    monkeypatch.setattr(_handmade, "trials", trials)
    res = analyze_export(write_export(tmp_path / "export"), tmp_path / "report")
    # the paper's condition: P1's accepted trials, 0.5, 0.5 and 1.0
    assert res["rq5"]["trials"] == 3
    assert res["rq5"]["share_near_half"] == pytest.approx(2 / 3)
    capped = res["preference_conditions"]["agency_cap, theta_max 20°"]
    assert capped["rq5"]["trials"] == 2
    assert capped["rq5"]["share_at_zero"] == pytest.approx(1 / 2)
    assert capped["rq6"]["share_perceptible_change"] == pytest.approx(1 / 2)  # std 0.15
    assert res["what_was_used"]["preference_trials_other_conditions"] == {
        "agency_cap, theta_max 20°": 2
    }
    report = (tmp_path / "report" / "report.html").read_text(encoding="utf-8")
    assert "agency_cap, theta_max 20°" in report


def test_an_export_without_the_cap_is_all_the_papers_condition(tmp_path):
    res = analyze_export(write_export(tmp_path / "export"), tmp_path / "report")
    assert res["rq5"]["trials"] == 5
    assert res["preference_conditions"] == {}
