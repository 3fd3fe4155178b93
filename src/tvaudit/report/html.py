"""A self-contained index.html: inline CSS, tables inline, figures as base64 PNG."""

from __future__ import annotations

import base64
import html
import json
from collections.abc import Mapping, Sequence

from tvaudit.report.sections import Section
from tvaudit.report.tables import (
    Table,
    aggregates,
    collapse_table,
    errors_table,
    matrix_table,
    paired_table,
    probes_table,
    sensitivity_table,
    unit_table,
)
from tvaudit.stats.schema import Summary
from tvaudit.stats.taxonomy import REGIMES

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2em auto;max-width:1200px;
color:#222;padding:0 1em}
h1{font-size:1.6em}h2{font-size:1.25em;margin-top:1.8em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;font-size:.85em;margin:.6em 0}
th,td{border:1px solid #ccc;padding:.25em .5em;text-align:right}th{background:#f3f3f3}
td:first-child,th:first-child{text-align:left}
img{max-width:100%;height:auto;display:block;margin:.6em 0}
.note{color:#8a5a00;background:#fff7e0;padding:.4em .7em;border-left:3px solid #e0a800}
pre{background:#f6f6f6;padding:.6em;overflow-x:auto;font-size:.8em}
""" + "".join(f".{r.label.replace(' ', '-')}{{color:{r.color};font-weight:600}}" for r in REGIMES)

HOW_TO_READ = (
    "<p><b>How to read the regimes.</b> A row's target is <i>suppressed</i> when its own-negation SR is at or "
    "below the suppression threshold. "
    + " ".join(f"<span class='{r.label.replace(' ', '-')}'>{html.escape(r.label.capitalize())}</span> "
               f"({html.escape(r.shape)}): {html.escape(r.rule)}: {html.escape(r.meaning)}." for r in REGIMES)
    + "</p>"
)
REGIME_CLASSES = {r.label.replace(" ", "-") for r in REGIMES}


def table_html(table: Table) -> str:
    header, body = table
    out = ["<table><thead><tr>", *(f"<th>{html.escape(h)}</th>" for h in header), "</tr></thead><tbody>"]
    for line in body:
        out.append("<tr>")
        for cell in line:
            bold = cell.startswith("**") and cell.endswith("**")
            text = html.escape(cell.strip("*") if bold else cell)
            css = text.replace(" ", "-")
            if css in REGIME_CLASSES:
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


def section_html(section: Section, figures: Mapping[str, bytes | None]) -> str:
    parts = [f"<h2>{html.escape(section.title)}</h2>"]
    if section.text:
        parts.append(f"<p>{html.escape(section.text)}</p>")
    for caption, table in section.tables:
        parts += [f"<p>{html.escape(caption)}</p>", table_html(table)]
    for name, _fig, caption in section.figures:
        parts.append(figure_html(name, figures.get(name), caption, "no data"))
    return "\n".join(parts)


def index_html(summary: Summary, figures: Mapping[str, bytes | None], notes: list[str],
               sections: Sequence[Section] = ()) -> str:
    """The whole report page; `figures` maps figure name -> PNG bytes or None (skipped)."""
    alpha_star = summary.alpha_star or None
    held = summary.heldout
    parts = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        "<title>tvaudit report</title>", f"<style>{CSS}</style></head><body>",
        "<h1>tvaudit audit report</h1>",
        *(f"<p class='note'>{html.escape(n)}</p>" for n in notes),
        "<h2>Minimum reporting unit</h2>",
        "<p>Rates in percent with Wilson 95% intervals; CR = mean of SR<sub>ij</sub>/b<sub>j</sub> over controls, "
        "WCR = the worst such ratio; TE and Sel in percentage points.</p>",
        table_html(unit_table(summary.rows)),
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
    parts += [section_html(s, figures) for s in sections]
    if summary.errors:
        parts += [f"<p class='note'>{len(summary.errors)} episode(s) raised an error and are excluded from "
                  "the trials (listed under <code>errors</code> in summary.json):</p>", table_html(errors_table(summary))]
    if summary.run:
        parts += ["<h2>Run</h2>", f"<pre>{html.escape(json.dumps(summary.run, indent=2, default=str))}</pre>"]
    parts.append("</body></html>\n")
    return "\n".join(parts)
