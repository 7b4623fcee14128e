"""The end-to-end latency test on the twin: a few page-gamepad steps, every stage seen in order.

Nothing here judges the times (the machine is shared); the figures are the
bench's (``soalab bench latency``).
"""

from __future__ import annotations

import json
import math

from playwright.sync_api import Browser

from backend.bench_latency import measure_steps
from backend.control.latency import STAGES, STAMPS, latency_figures

FIGURE = {"p50", "p95", "max"}


def test_a_few_page_steps_on_the_twin_pass_every_stage_in_order(browser: Browser):
    measured = measure_steps(robot="twin", input_name="page", steps=3, browser=browser)
    assert len(measured.records) == 3
    assert measured.incomplete_steps == 0
    assert measured.loop_hz == 500.0
    # The pages' stamps are on the loop's clock to within the alignment's half round trip.
    slack = measured.clock_uncertainty_s
    assert slack >= 0.0
    for record in measured.records:
        assert set(record) == set(STAMPS)
        times = [record[name] for name in STAMPS]
        assert all(math.isfinite(t) for t in times), record
        for name, start, end in STAGES:
            assert record[end] >= record[start] - slack, (name, record)

    report = latency_figures("twin", "page", measured.records)
    out = json.loads(json.dumps(report))  # as the command line prints it
    assert {"robot", "input", "steps", "end_to_end_ms", "drawn_ms", "stages_ms"} <= set(out)
    assert (out["robot"], out["input"], out["steps"]) == ("twin", "page", 3)
    assert set(out["end_to_end_ms"]) == FIGURE and set(out["drawn_ms"]) == FIGURE
    assert list(out["stages_ms"]) == [name for name, _, _ in STAGES]
    for figure in [out["end_to_end_ms"], out["drawn_ms"], *out["stages_ms"].values()]:
        assert set(figure) == FIGURE
        assert figure["p50"] <= figure["p95"] <= figure["max"]
    assert out["end_to_end_ms"]["max"] <= out["drawn_ms"]["max"]
