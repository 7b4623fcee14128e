"""The whole analysis of one export into a report folder.

``analyze_export(export, out)`` reads the export (``load``), selects the data
(``selection``), computes RQ1–RQ6 (``rq``), draws the figures (``figures``) and
writes, into ``out``:

- ``results.json``: every result (see ``analyze_export``'s return value);
- ``report.html``: the self-contained report;
- ``figures/<name>.png`` and ``.svg``; ``tables/<name>.csv``.

A line per stage goes to ``progress`` (the CLI: stderr).
"""

from __future__ import annotations

import datetime as dt
import json
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from backend.analysis import figures as fig
from backend.analysis import rq
from backend.analysis.load import REQUIRED_COLUMNS, load_export
from backend.analysis.report import render
from backend.analysis.selection import select
from backend.export import export_store

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from backend.storage.store import DatabaseTrialStore

Progress = Callable[[str], None]

#: The export files the analysis reads (what ``analyze_store`` exports: no samples, no events).
ANALYSIS_FILES: Final = tuple(f"{name}.csv" for name in REQUIRED_COLUMNS)


def _quiet(_: str) -> None:
    pass


def analyze_export(
    export: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    progress: Progress | None = None,
    label: str | None = None,
    source: str | None = None,
) -> dict[str, Any]:
    """Analyse the export at ``export`` (folder or zip) into folder ``out``; the results.

    The results (also ``out/results.json``): ``participants`` (with data used),
    ``rq1`` … ``rq6`` (see ``backend.analysis.rq``), ``what_was_used`` and
    ``meta`` (source, codebook version, time). ``label`` is shown on the report
    (e.g. "synthetic data"); ``source`` names the data
    (default: the export's path). ``AnalysisInputError`` before anything is written
    when the export cannot be analysed.
    """
    say = progress or _quiet
    t0 = time.perf_counter()

    def stage(text: str) -> None:
        say(f"analyze: {text} ({time.perf_counter() - t0:.2f} s)")

    data = load_export(export)
    stage(
        f"read {export} (codebook version {data.codebook_version}; "
        f"{len(data['trials'])} trials, {len(data['survey_responses'])} answers)"
    )
    sel = select(data)
    stage(f"selected the data: {sel.usage['participants_with_data']} participants")

    tables: dict[str, Any] = {}
    results: dict[str, Any] = {"participants": sel.usage["participants_with_data"]}
    steps: list[tuple[str, rq.Result]] = []
    steps.append(("rq1", rq.rq1(sel.perception)))
    steps.append(("rq2", rq.rq2(sel.soa)))
    steps.append(("rq3", rq.rq3(sel.soa_points, data.missing("trials", "path_length_to_grasp_m"))))
    steps.append(("rq4", rq.rq4(sel.soa_points)))
    steps.append(("rq5", rq.rq5(sel.preference)))
    steps.append(("rq6", rq.rq6(sel.preference)))
    for name, (result, tabs) in steps:
        results[name] = result
        tables.update(tabs)
    # Preference trials under another assistance (the agency cap): RQ5 and RQ6 again, as a
    # condition of their own, never pooled with the paper's.
    results["preference_conditions"] = {}
    for condition, trials_under in sel.preference_conditions.items():
        (r5, _), (r6, _) = rq.rq5(trials_under), rq.rq6(trials_under)
        results["preference_conditions"][condition] = {"rq5": r5, "rq6": r6}
    results["what_was_used"] = {
        **sel.usage,
        "n": {
            "rq1": len(sel.perception),
            "rq2": {item: results["rq2"]["items"][item]["kruskal"]["N"] for item in rq.SOA_ITEMS},
            "rq3": results["rq3"]["n"],
            "rq4": results["rq4"]["n"],
            "rq5": results["rq5"]["trials"],
            "rq6": results["rq6"]["trials"],
        },
    }
    left = sel.left_out
    tables["trials_left_out"] = left[
        [
            c
            for c in ("id", "participant_code", "session_id", "phase", "step", "attempt", "status")
            if c in left.columns
        ]
        + ["reason"]
    ]
    meta = {
        "source": source or str(export),
        "codebook_version": data.codebook_version,
        "formats": data.formats,
        "generated_at": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }
    if label:
        meta["label"] = label
    results["meta"] = meta
    stage("computed RQ1-RQ6")

    made: dict[str, Figure] = {"rq1_perception": fig.rq1_figure(tables["rq1_by_delta"])}
    made["rq2_soa"] = fig.rq2_figure(tables["rq2_by_alpha"])
    if "rq3_points" in tables and results["rq3"]["n"]:
        made["rq3_soa_path"] = fig.rq3_figure(tables["rq3_points"])
    if results["rq4"]["n"]:
        made["rq4_theta_soa"] = fig.rq4_figure(tables["rq4_points"])
    if results["rq5"]["trials"]:
        made["rq5_alpha_mean_hist"] = fig.rq5_figure(
            tables["rq5_mean_alpha_hist"], results["rq5"]["trials"]
        )
    if results["rq6"]["trials"]:
        made["rq6_changes"] = fig.rq6_figure(results["rq6"]["changes_per_trial_hist"])

    out_dir = Path(out)
    (out_dir / "tables").mkdir(parents=True, exist_ok=True)
    png: dict[str, bytes] = {}
    for name, figure in made.items():
        paths = fig.save(figure, out_dir / "figures", name)
        png[name] = paths["png"].read_bytes()
    stage(f"drew {len(made)} figures")
    for name, table in tables.items():
        table.to_csv(out_dir / "tables" / f"{name}.csv", index=name.startswith("rq2_conover"))
    (out_dir / "results.json").write_text(
        json.dumps(results, indent=1, ensure_ascii=False, allow_nan=False) + "\n",
        encoding="utf-8",
    )
    (out_dir / "report.html").write_text(render(results, png, tables, meta), encoding="utf-8")
    stage(f"wrote {out_dir / 'report.html'}, results.json, {len(tables)} tables")
    return results


def analyze_store(
    store: DatabaseTrialStore,
    out: str | os.PathLike[str],
    *,
    progress: Progress | None = None,
    label: str | None = None,
    source: str | None = None,
) -> dict[str, Any]:
    """Export the study's trial-level files (no samples) to a temporary folder, analyse them."""
    with tempfile.TemporaryDirectory(prefix="soalab-analysis-") as tmp:
        export_store(store, tmp, progress=progress, files=ANALYSIS_FILES)
        return analyze_export(
            tmp, out, progress=progress, label=label, source=source or store.label
        )
