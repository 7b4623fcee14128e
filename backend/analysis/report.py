"""``report.html``: one self-contained page (figures embedded as base64 PNG, no external files).

It states each result as the paper does (``H(4, N=120) = 66.62, p = 1.18e-13``,
``r(118) = 0.52``), shows every figure and table, says "not enough data" (with
the reason) where a test could not run, and lists what was used.
"""

from __future__ import annotations

import base64
import html
from typing import Any

import pandas as pd

from backend.analysis.selection import ALPHAS, DELTAS, SOA_ITEMS

_STYLE = """
body { font-family: system-ui, sans-serif; max-width: 60rem; margin: 2rem auto; padding: 0 1rem;
       color: #222; line-height: 1.45; }
h1 { font-size: 1.6rem; } h2 { margin-top: 2.2rem; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.6rem 0; font-size: 0.85rem; }
th, td { border: 1px solid #ccc; padding: 0.2rem 0.5rem; text-align: right; }
th { background: #f3f3f3; } .stat { font-family: ui-monospace, monospace; }
.nodata { color: #a33; font-weight: 600; } .meta { color: #666; font-size: 0.9rem; }
img { max-width: 100%; }
"""


def fmt_p(p: float | None) -> str:
    """A p value as the paper writes it: 3 significant digits, e notation below 0.001."""
    if p is None:
        return "–"
    return f"{p:.3g}" if p >= 1e-3 else f"{p:.2e}"


def _f(x: float | None, digits: int = 3) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.1f} %"


def _nodata(reason: str | None) -> str:
    return f'<p class="nodata">{html.escape(reason)}</p>' if reason else ""


def _img(png: bytes | None, alt: str) -> str:
    if png is None:
        return ""
    data = base64.b64encode(png).decode("ascii")
    return f'<p><img alt="{html.escape(alt)}" src="data:image/png;base64,{data}"></p>'


def _table(df: pd.DataFrame, index: bool = False) -> str:
    return df.to_html(index=index, na_rep="–", float_format=lambda v: f"{v:.4g}", border=0)


def _pearson_text(res: dict[str, Any]) -> str:
    if res.get("pearson_r") is None:
        return _nodata(res.get("reason"))
    return (
        f'<p class="stat">r({res["df"]}) = {res["pearson_r"]:.2f}, p = {fmt_p(res["p"])} '
        f"(n = {res['n']})</p>"
    )


def _usage(usage: dict[str, Any]) -> str:
    t, pr, soa = usage["trials"], usage["perception_rounds"], usage["soa_rounds"]
    left = ", ".join(f"{k}: {v}" for k, v in t["left_out"].items())
    rows = [
        ("participants enrolled", usage["participants_enrolled"]),
        ("participants with data used", usage["participants_with_data"]),
        (
            "sessions complete / incomplete",
            f"{usage['sessions']['complete']} / {usage['sessions']['incomplete']}",
        ),
        ("trials in the export", t["in_export"]),
        ("… outside a session (not analysed)", t["outside_sessions"]),
        ("… of training phases (not analysed)", t["not_analysed_phases"]),
        ("… perception and preference trials accepted", t["accepted_analysed"]),
        ("… perception and preference trials left out", left),
        ("perception rounds / answered (RQ1)", f"{pr['in_export']} / {pr['answered']}"),
        ("SoA rounds answered / used (RQ2–RQ4)", f"{soa['answered']} / {soa['used']}"),
        ("… rated trial not accepted", soa["rated_trial_not_accepted"]),
        ("… α not one of 0, 0.25, 0.5, 0.75, 1", soa["alpha_not_in_plan_set"]),
        ("… items missing", soa["items_missing"]),
        ("preference trials used (RQ5, RQ6)", usage["preference_trials"]),
    ]
    body = "".join(
        f"<tr><th style='text-align:left'>{html.escape(k)}</th><td>{html.escape(str(v))}</td></tr>"
        for k, v in rows
    )
    return f"<table>{body}</table>"


def render(
    results: dict[str, Any],
    figures: dict[str, bytes],
    tables: dict[str, pd.DataFrame],
    meta: dict[str, Any],
) -> str:
    """The report page. ``figures``: PNG bytes by name; ``tables``: by name; ``meta``: source."""
    parts = [
        "<!doctype html><html lang='en'><head><meta charset='utf-8'>",
        "<title>SoA Lab analysis</title>",
        f"<style>{_STYLE}</style></head><body>",
        "<h1>SoA Lab: the paper's analyses RQ1–RQ6</h1>",
        f"<p class='meta'>Export: {html.escape(str(meta['source']))} · codebook version "
        f"{meta['codebook_version']} · {html.escape(str(meta['generated_at']))}",
    ]
    if meta.get("label"):
        parts.append(f" · <strong>{html.escape(str(meta['label']))}</strong>")
    parts.append("</p>")

    parts.append("<h2>What was used</h2>")
    parts.append(
        "<p>Accepted trial of a step: the experimenter confirmed it; of several, the newest "
        "attempt. Trials left out: interrupted, not accepted, or re-run (superseded).</p>"
    )
    parts.append(_usage(results["what_was_used"]))
    if "trials_left_out" in tables and len(tables["trials_left_out"]):
        parts.append("<details><summary>Trials left out</summary>")
        parts.append(_table(tables["trials_left_out"]))
        parts.append("</details>")

    r1 = results["rq1"]
    parts.append("<h2>RQ1: how far apart must α be to be perceived?</h2>")
    parts.append(_nodata(r1.get("reason")))
    parts.append(_img(figures.get("rq1_perception"), "RQ1 stacked bars"))
    parts.append(_table(tables["rq1_by_delta"]))
    parts.append(
        f"<p class='meta'>Δ ∈ {', '.join(f'{d:g}' for d in DELTAS)}; at Δ = 0 the "
        "right answer is “equal”.</p>"
    )

    r2 = results["rq2"]["items"]
    parts.append("<h2>RQ2: sense of agency by α</h2>")
    parts.append(_img(figures.get("rq2_soa"), "RQ2 bars per item"))
    for item in SOA_ITEMS:
        entry = r2[item]
        k = entry["kruskal"]
        parts.append(f"<h3>{html.escape(item)}</h3>")
        if k["H"] is None:
            parts.append(_nodata(f"Kruskal–Wallis: {k.get('reason')}"))
        else:
            parts.append(
                f'<p class="stat">H({k["df"]}, N={k["N"]}) = {k["H"]:.2f}, p = {fmt_p(k["p"])}</p>'
            )
        by = pd.DataFrame(entry["by_alpha"])
        parts.append(_table(by))
        if entry["conover_holm"] is None:
            parts.append(_nodata(f"Conover–Iman (Holm): {entry.get('conover_holm_reason')}"))
        else:
            cells = pd.DataFrame(
                [[fmt_p(v) for v in row] for row in entry["conover_holm"]],
                index=[f"α {a:g}" for a in ALPHAS],
                columns=[f"α {a:g}" for a in ALPHAS],
            )
            parts.append("<p>Conover–Iman post-hoc p, Holm-corrected:</p>")
            parts.append(_table(cells, index=True))

    parts.append("<h2>RQ3: sense of agency and trajectory length</h2>")
    parts.append(_pearson_text(results["rq3"]))
    parts.append(_img(figures.get("rq3_soa_path"), "RQ3 scatter"))
    parts.append("<h2>RQ4: disagreement θd and sense of agency</h2>")
    parts.append(_pearson_text(results["rq4"]))
    parts.append(_img(figures.get("rq4_theta_soa"), "RQ4 scatter"))

    r5 = results["rq5"]
    parts.append("<h2>RQ5: the preferred α</h2>")
    parts.append(_nodata(r5.get("reason")))
    parts.append(
        f"<p>{r5['trials']} trials: mean α within 0.05 of 0.5: {_pct(r5['share_near_half'])}; "
        f"at least 0.95: {_pct(r5['share_near_one'])}; exactly 0: "
        f"{_pct(r5['share_at_zero'])}.</p>"
    )
    parts.append(_img(figures.get("rq5_alpha_mean_hist"), "RQ5 histogram"))

    r6 = results["rq6"]
    parts.append("<h2>RQ6: how often α is changed</h2>")
    parts.append(_nodata(r6.get("reason")))
    parts.append(
        f"<p>{r6['trials']} trials: α standard deviation exactly 0: "
        f"{_pct(r6['share_std_zero'])}; a perceptible change (std ≥ 0.1): "
        f"{_pct(r6['share_perceptible_change'])}.</p>"
    )
    parts.append(_img(figures.get("rq6_changes"), "RQ6 changes per trial"))
    hist = r6["changes_per_trial_hist"]
    parts.append(_table(pd.DataFrame([hist], index=["trials"]), index=True))
    others = results.get("preference_conditions") or {}
    if others:
        parts.append("<h2>RQ5 and RQ6 under other assistance conditions</h2>")
        parts.append(
            "<p>Recorded preference trials that ran under another assistance (the agency "
            "cap lowers the dial's α where the arm would turn more than θmax from the "
            "joystick) are not pooled with the paper's: each condition on its own.</p>"
        )
    for label, res in others.items():
        c5, c6 = res["rq5"], res["rq6"]
        parts.append(f"<h3>{html.escape(label)}</h3>")
        parts.append(_nodata(c5.get("reason")))
        parts.append(
            f"<p>{c5['trials']} trials: mean α within 0.05 of 0.5: "
            f"{_pct(c5['share_near_half'])}; at least 0.95: {_pct(c5['share_near_one'])}; "
            f"exactly 0: {_pct(c5['share_at_zero'])}. α std exactly 0: "
            f"{_pct(c6['share_std_zero'])}; std ≥ 0.1: "
            f"{_pct(c6['share_perceptible_change'])}; changes per trial "
            f"{html.escape(str(c6['changes_per_trial_hist']))}.</p>"
        )
    parts.append("</body></html>")
    return "\n".join(p for p in parts if p)
