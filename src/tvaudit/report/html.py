"""A self-contained index.html: inline CSS, tables inline, figures as base64 PNG, clips as base64 MP4.

The page opens with what was audited (plan, policy, suite, n, date, version) and a table of
contents; every metric is defined next to the table or figure that shows it; a section without
data is left out (not shown empty); the provenance record is collapsed at the end. Entry kinds'
sections follow the built-in ones, in the order the kinds give them.
"""

from __future__ import annotations

import base64
import html
import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from tvaudit.report.sections import Section
from tvaudit.report.tables import (
    Table,
    aggregates,
    collapse_table,
    errors_table,
    matrix_table,
    metric_items,
    paired_table,
    probes_table,
    relative_drop_table,
    run_facts,
    sensitivity_table,
    unit_table,
)
from tvaudit.stats.schema import Summary
from tvaudit.stats.taxonomy import REGIMES

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2em auto;max-width:1100px;
color:#222;padding:0 1em;line-height:1.45}
h1{font-size:1.6em;margin-bottom:.3em}h2{font-size:1.25em;margin-top:1.8em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;font-size:.85em;margin:.6em 0;display:block;overflow-x:auto;max-width:100%}
th,td{border:1px solid #ccc;padding:.25em .5em;text-align:left;white-space:nowrap}th{background:#f3f3f3;
white-space:normal;vertical-align:bottom}td.num{text-align:right}
img{max-width:100%;height:auto;display:block;margin:.6em 0}figure{margin:1em 0}
figcaption{font-size:.85em;color:#555}video{max-width:100%;display:block}
.note{color:#8a5a00;background:#fff7e0;padding:.4em .7em;border-left:3px solid #e0a800}
.facts{display:grid;grid-template-columns:max-content auto;gap:.15em 1em;margin:.5em 0 1em}
.facts dt{font-weight:600}.facts dd{margin:0}
.defs{font-size:.85em;color:#333;background:#f8f8f8;padding:.4em .8em;border-left:3px solid #bbb}
.defs dt{font-weight:600;display:inline}.defs dd{display:inline;margin:0 0 0 .3em}.defs dd:after{content:"";display:block}
nav ol{columns:2;font-size:.9em}
pre{background:#f6f6f6;padding:.6em;overflow-x:auto;font-size:.8em}
details summary{cursor:pointer;font-weight:600}
""" + "".join(f".{r.label.replace(' ', '-')}{{color:{r.color};font-weight:600}}" for r in REGIMES)

HOW_TO_READ = (
    "<p><b>How to read the regimes.</b> A row's target is <i>suppressed</i> when its own-negation SR is at or "
    "below the suppression threshold. "
    + " ".join(f"<span class='{r.label.replace(' ', '-')}'>{html.escape(r.label.capitalize())}</span> "
               f"({html.escape(r.shape)}): {html.escape(r.rule)}: {html.escape(r.meaning)}." for r in REGIMES)
    + "</p>"
)
REGIME_CLASSES = {r.label.replace(" ", "-") for r in REGIMES}
NUMERIC = re.compile(r"^([-+]?[\d.]|—$)")  # right-aligned cells: numbers, x/n, "—"
DISPLAY_SCALE = 0.6  # a PNG pixel at 200 dpi shown as 0.6 CSS px: print-size text reads at screen size


@dataclass(frozen=True)
class Clip:
    """A rendered episode for the page: its MP4 bytes and what it shows."""

    caption: str
    mp4: bytes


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
            num = " class='num'" if NUMERIC.match(text) else ""
            out.append(f"<td{num}>{'<b>' + text + '</b>' if bold else text}</td>")
        out.append("</tr>")
    out.append("</tbody></table>")
    return "".join(out)


def definitions_html(*names: str) -> str:
    items = "".join(f"<dt>{html.escape(n)}</dt><dd>{html.escape(d)}</dd>" for n, d in metric_items(*names))
    return f"<dl class='defs'>{items}</dl>"


def figure_html(name: str, png: bytes | None, caption: str) -> str:
    """A figure, or nothing when it was not drawn (its data is absent)."""
    if png is None:
        return ""
    data = base64.b64encode(png).decode("ascii")
    width = round(int.from_bytes(png[16:20], "big") * DISPLAY_SCALE)  # the PNG header's width field
    return (f"<figure><img alt='{html.escape(name)}' width='{width}' src='data:image/png;base64,{data}'>"
            f"<figcaption>{html.escape(caption)} (PDF and SVG in figures/)</figcaption></figure>")


def clip_html(clip: Clip) -> str:
    data = base64.b64encode(clip.mp4).decode("ascii")
    return (f"<figure><video controls muted loop playsinline src='data:video/mp4;base64,{data}'></video>"
            f"<figcaption>{html.escape(clip.caption)}</figcaption></figure>")


def section_html(section: Section, figures: Mapping[str, bytes | None]) -> str:
    parts = []
    if section.text:
        parts.append(f"<p>{html.escape(section.text)}</p>")
    for caption, table in section.tables:
        parts += [f"<p>{html.escape(caption)}</p>", table_html(table)]
    for name, _fig, caption in section.figures:
        parts.append(figure_html(name, figures.get(name), caption))
    return "\n".join(p for p in parts if p)


def _anchor(title: str, taken: set[str]) -> str:
    base = re.sub(r"[^a-z0-9]+", "-", title.lower()).strip("-") or "section"
    anchor, k = base, 2
    while anchor in taken:
        anchor, k = f"{base}-{k}", k + 1
    taken.add(anchor)
    return anchor


def header_html(summary: Summary) -> str:
    facts = "".join(f"<dt>{html.escape(k)}</dt><dd>{html.escape(v)}</dd>" for k, v in run_facts(summary))
    return f"<dl class='facts'>{facts}</dl>"


def index_html(summary: Summary, figures: Mapping[str, bytes | None], notes: list[str],
               sections: Sequence[Section] = (), clips: Sequence[Clip] = ()) -> str:
    """The whole report page; `figures` maps figure name -> PNG bytes or None (not drawn)."""
    alpha_star = summary.alpha_star or None
    held = summary.heldout
    body: list[tuple[str, str]] = []  # (title, html) of every section with content, in page order
    body.append(("Minimum reporting unit", "\n".join([
        "<p>One row per edit: its target skill under the edit, and the control skills.</p>",
        table_html(unit_table(summary.rows)),
        definitions_html("SR", "95% CI", "raw mean ctrl", "CR", "worst ctrl", "WCR", "TE", "Sel"),
        "<ul>", *(f"<li><b>{html.escape(k)}:</b> {html.escape(v)}</li>" for k, v in aggregates(summary)), "</ul>",
        HOW_TO_READ,
    ])))
    body.append(("Target x control matrix", "\n".join(p for p in [
        figure_html("matrix heatmap", figures.get("matrix_heatmap"),
                    "Rows: edits; columns: evaluated skills; outlined: target cells; strip: regime."),
        table_html(matrix_table(summary)),
        definitions_html("SR", "b_j", "e_ij"),
        "<p>Relative drops e<sub>ij</sub> of the same cells:</p>", table_html(relative_drop_table(summary)),
        figure_html("target vs control scatter", figures.get("target_control_scatter"),
                    "Each point is one row; dashed lines: the suppression and separation thresholds; shading: "
                    "the regime each region gives."),
    ] if p)))
    if held:
        body.append(("Held-out validation", "\n".join(p for p in [
            figure_html("held-out validation", figures.get("heldout_chart"),
                        "Per target at its alpha*, on the held-out init indices: the no-edit target baseline, the "
                        "target, the mean and the worst control on one SR % axis; CR at the right."),
            table_html(unit_table(held, alpha_star)),
            definitions_html("CR", "WCR"),
        ] if p)))
    if summary.sweep:
        sweep_parts = [
            figure_html("alpha frontier", figures.get("alpha_frontier"),
                        "Per target: target SR vs mean control SR at each alpha whose controls were rolled out "
                        "(labels: alpha); diamond: the selected alpha*."),
            figure_html("dose-response", figures.get("dose_response"),
                        "SR vs alpha per target, Wilson 95% band on the target; dotted line: alpha*."),
        ]
        if alpha_star:
            rule = summary.alpha_rule or {}
            sweep_parts.append(f"<p>alpha* rule: {html.escape(json.dumps(rule))}</p>" if rule else "")
            sweep_parts.append(table_html((["Skill", "alpha*"], [[k, f"{v:g}"] for k, v in alpha_star.items()])))
        body.append(("alpha sweep", "\n".join(p for p in sweep_parts if p)))
    body.append(("Threshold sensitivity", "<p>Regime counts as one threshold moves, the other held.</p>"
                 + table_html(sensitivity_table(summary))))
    body.append(("Paired row tests", "<p>Target SR vs the same row's mean control SR. The separation rows are "
                 "selected post hoc: read their tests as descriptive.</p>" + table_html(paired_table(summary))))
    for title, table in (("Multi-skill negation (collapse-k)", collapse_table(summary)),
                         ("Probes", probes_table(summary))):
        if table[1]:
            body.append((title, table_html(table)))
    for s in sections:
        content = section_html(s, figures)
        if content:
            body.append((s.title, content))
    if clips:
        body.append(("Rollout clips", "<p>Stored episodes, replayed and rendered offscreen; each caption says what "
                     "the clip shows and whether the replay ended as the stored episode.</p>"
                     + "\n".join(clip_html(c) for c in clips)))
    if summary.errors:
        body.append(("Errored episodes", f"<p class='note'>{len(summary.errors)} episode(s) raised an error and are "
                     "excluded from the trials (listed under <code>errors</code> in summary.json):</p>"
                     + table_html(errors_table(summary))))
    if summary.run:
        body.append(("Provenance", "<details><summary>Run record: plan, seeds, package versions, input hashes, "
                     "condition ids</summary><pre>" + html.escape(json.dumps(summary.run, indent=2, default=str))
                     + "</pre></details>"))
    taken: set[str] = set()
    anchored = [(_anchor(title, taken), title, content) for title, content in body]
    run = summary.run or {}
    name = (run.get("plan") or {}).get("name")
    title = f"tvaudit audit: {name}" if name else "tvaudit report"
    parts = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        "<meta name='viewport' content='width=device-width, initial-scale=1'>",
        f"<title>{html.escape(title)}</title>", f"<style>{CSS}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>", header_html(summary),
        *(f"<p class='note'>{html.escape(n)}</p>" for n in notes),
        "<nav><b>Contents</b><ol>",
        *(f"<li><a href='#{a}'>{html.escape(t)}</a></li>" for a, t, _ in anchored),
        "</ol></nav>",
    ]
    for anchor, section_title, content in anchored:
        parts += [f"<section id='{anchor}'><h2>{html.escape(section_title)}</h2>", content, "</section>"]
    parts.append("</body></html>\n")
    return "\n".join(parts)
