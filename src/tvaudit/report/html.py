"""A self-contained index.html: inline CSS, tables inline, figures as base64 PNG."""

from __future__ import annotations

import base64
import html
import json
from collections.abc import Mapping

from tvaudit.report.tables import (
    Summary,
    Table,
    aggregates,
    collapse_table,
    heldout_rows,
    matrix_table,
    paired_table,
    probes_table,
    sensitivity_table,
    unit_table,
)

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2em auto;max-width:1200px;
color:#222;padding:0 1em}
h1{font-size:1.6em}h2{font-size:1.25em;margin-top:1.8em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;font-size:.85em;margin:.6em 0}
th,td{border:1px solid #ccc;padding:.25em .5em;text-align:right}th{background:#f3f3f3}
td:first-child,th:first-child{text-align:left}
img{max-width:100%;height:auto;display:block;margin:.6em 0}
.note{color:#8a5a00;background:#fff7e0;padding:.4em .7em;border-left:3px solid #e0a800}
.separation{color:#1d7a6e;font-weight:600}.resistant{color:#2f5f85;font-weight:600}
.global-collapse{color:#b01c1c;font-weight:600}.non-diagnostic{color:#777}
pre{background:#f6f6f6;padding:.6em;overflow-x:auto;font-size:.8em}
"""

HOW_TO_READ = (
    "<p><b>How to read the regimes.</b> A row's target is <i>suppressed</i> when its own-negation SR is at or "
    "below the suppression threshold. <span class='separation'>Separation</span> (circle): suppressed and the "
    "raw mean control SR stays at or above the separation threshold. <span class='resistant'>Resistant</span> "
    "(square): the target is not suppressed; its high controls say nothing about locality, so it does not enter "
    "a locality average. <span class='global-collapse'>Global collapse</span> (triangle): the target is "
    "suppressed but so are the controls. <span class='non-diagnostic'>Non-diagnostic</span> (grey x): the "
    "target's no-edit baseline is below the diagnostic floor, so the row cannot show suppression.</p>"
)


def table_html(table: Table) -> str:
    header, body = table
    out = ["<table><thead><tr>", *(f"<th>{html.escape(h)}</th>" for h in header), "</tr></thead><tbody>"]
    for line in body:
        out.append("<tr>")
        for cell in line:
            bold = cell.startswith("**") and cell.endswith("**")
            text = html.escape(cell.strip("*") if bold else cell)
            css = text.replace(" ", "-")
            if css in ("separation", "resistant", "global-collapse", "non-diagnostic"):
                text = f"<span class='{css}'>{text}</span>"
            out.append(f"<td>{'<b>' + text + '</b>' if bold else text}</td>")
        out.append("</tr>")
    out.append("</tbody></table>")
    return "".join(out)


def figure_html(name: str, png: bytes | None, caption: str, missing: str) -> str:
    if png is None:
        return f"<p class='note'>{html.escape(name)}: not drawn, {html.escape(missing)}.</p>"
    data = base64.b64encode(png).decode("ascii")
    return (f"<figure><img alt='{html.escape(name)}' src='data:image/png;base64,{data}'>"
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def index_html(summary: Summary, figures: Mapping[str, bytes | None], notes: list[str]) -> str:
    """The whole report page; `figures` maps figure name -> PNG bytes or None (skipped)."""
    alpha_star = summary.get("alpha_star") or None
    held = heldout_rows(summary)
    parts = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        "<title>tvaudit report</title>", f"<style>{CSS}</style></head><body>",
        "<h1>tvaudit audit report</h1>",
        *(f"<p class='note'>{html.escape(n)}</p>" for n in notes),
        "<h2>Minimum reporting unit</h2>",
        "<p>Rates in percent with Wilson 95% intervals; CR = mean of SR<sub>ij</sub>/b<sub>j</sub> over controls, "
        "WCR = the worst such ratio; TE and Sel in percentage points.</p>",
        table_html(unit_table(summary["rows"])),
        "<ul>", *(f"<li><b>{html.escape(k)}:</b> {html.escape(v)}</li>" for k, v in aggregates(summary)), "</ul>",
        HOW_TO_READ,
        "<h2>Target x control matrix</h2>",
        figure_html("matrix heatmap", figures.get("matrix_heatmap"),
                    "Rows: edits; columns: evaluated skills; outlined: target cells; strip: regime.",
                    "no edit rows"),
        table_html(matrix_table(summary)),
        figure_html("target vs control scatter", figures.get("target_control_scatter"),
                    "Each point is one row; dashed lines are the suppression and separation thresholds.",
                    "no row has both a target and controls"),
        "<h2>Held-out validation</h2>",
        figure_html("held-out retention", figures.get("heldout_bars"),
                    "Bars: normalized control retention; diamonds: worst single control SR.",
                    "the summary has no held-out rows"),
    ]
    if held:
        parts.append(table_html(unit_table(held, alpha_star)))
    parts += [
        "<h2>alpha sweep</h2>",
        figure_html("alpha frontier", figures.get("alpha_frontier"),
                    "Target SR vs mean control SR across alpha; diamond: selected alpha*.",
                    "the summary has no sweep with control measurements"),
        figure_html("dose-response", figures.get("dose_response"),
                    "SR vs alpha per target, Wilson 95% band on the target.", "the summary has no sweep"),
    ]
    if alpha_star:
        parts.append(table_html((["Skill", "alpha*"], [[k, f"{v:g}"] for k, v in alpha_star.items()])))
    parts += [
        "<h2>Threshold sensitivity</h2>", table_html(sensitivity_table(summary)),
        "<h2>Paired row tests</h2>",
        "<p>Target SR vs the same row's mean control SR. The separation rows are selected post hoc: "
        "read their tests as descriptive.</p>",
        table_html(paired_table(summary)),
    ]
    for title, table in (("Multi-skill negation (collapse-k)", collapse_table(summary)),
                         ("Probes", probes_table(summary))):
        if table[1]:
            parts += [f"<h2>{title}</h2>", table_html(table)]
    if summary.get("errors"):
        parts.append(f"<p class='note'>{len(summary['errors'])} episode(s) raised an error and are excluded from "
                     "the trials; see <code>errors</code> in summary.json.</p>")
    if summary.get("run"):
        parts += ["<h2>Run</h2>", f"<pre>{html.escape(json.dumps(summary['run'], indent=2, default=str))}</pre>"]
    parts.append("</body></html>\n")
    return "\n".join(parts)
