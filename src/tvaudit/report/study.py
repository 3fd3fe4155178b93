"""The combined report of a study directory: the cross-architecture tally, the target x control
matrices side by side, and the sections the entry kinds add from every pair's summary (the
training-seed and LoRA-rank probes). Read from study.json and each pair's summary.json (checked
against its cells.csv) alone; a tally that no
longer matches the pairs' summaries is refused as stale."""

from __future__ import annotations

import html
import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from tvaudit.errors import TvauditError
from tvaudit.files import write_atomic
from tvaudit.report import figures as F
from tvaudit.report.html import CSS, figure_html, section_html, table_html
from tvaudit.report.sections import Section
from tvaudit.report.tables import Table, markdown_table, matrix_table, pct
from tvaudit.report.writer import load_summary, render_figures, section_markdown, write_figures
from tvaudit.stats.schema import Summary
from tvaudit.stats.tally import tally_row
from tvaudit.stats.taxonomy import REGIMES

STUDY_JSON = "study.json"
STUDY_SCHEMA = "tvaudit.study/1"
TALLY_NOTE = ("Regime counts over each pair's negation matrix at the matrix alpha (non-diagnostic: target baseline "
              "below the floor, shown, not classified); off-diagonal mean over every row with a target; separation "
              "CR: mean normalized control retention of the separation rows; held-out CR: normalized control "
              "retention of each alpha* on the held-out init indices, mean [min, max] over its rows; alpha*: the "
              "sweep's selected alphas, [min, max] (targets with one).")


def read_study_json(path: Path, finished: bool = False) -> dict[str, Any]:
    """study.json, checked to be one (and, with `finished`, of a study whose every pair is audited)."""
    try:
        data = json.loads(path.read_bytes())
    except OSError as e:
        raise TvauditError(f"cannot read {path}: {e.strerror or e}") from e
    except ValueError as e:
        raise TvauditError(f"{path}: not a tvaudit study record ({e})") from None
    if not isinstance(data, dict) or data.get("schema") != STUDY_SCHEMA:
        raise TvauditError(f"{path} is not a tvaudit study record (schema {STUDY_SCHEMA})")
    if finished and not data.get("complete"):
        raise TvauditError(f"{path.parent}: the study is not finished (its pairs are still being audited, or it was "
                           "interrupted); rerun the same `tvaudit study` command to resume it")
    return data


def read_study(study_dir: Path) -> tuple[dict[str, Any], list[tuple[dict[str, Any], Summary]]]:
    """study.json and each pair's summary; the recorded tally must be the summaries' own."""
    study = read_study_json(study_dir / STUDY_JSON, finished=True)
    pairs = []
    for pair, row in zip(study["pairs"], study["tally"], strict=True):
        summary, _ = load_summary(study_dir / pair["run_dir"])
        if row != {"head": pair["head"], "suite": pair["suite"], "run_dir": pair["run_dir"], **tally_row(summary)}:
            raise TvauditError(f"{study_dir / STUDY_JSON}: the tally row of {pair['run_dir']} does not match its "
                               "summary.json (stale); rerun the study to rewrite it")
        pairs.append((pair, summary))
    return study, pairs


def _spread(s: Mapping[str, Any], fmt: str, mean: bool) -> str:
    if not s["n"]:
        return "—"
    return (f"{s['mean']:{fmt}} " if mean else "") + f"[{s['min']:{fmt}}, {s['max']:{fmt}}] ({s['n']})"


def tally_table(rows: Sequence[Mapping[str, Any]]) -> Table:
    header = ["Head", "Suite", "Rows", *(r.label.capitalize() for r in REGIMES), "Off-diag mean % (cells)",
              "Separation CR %", "Held-out CR % mean [min, max] (rows)", "alpha* [min, max] (targets)",
              "Any separation row"]
    body = [[r["head"], r["suite"], str(r["rows"]), *(str(r["regime_counts"][g.name]) for g in REGIMES),
             f"{pct(r['offdiag_mean'])} ({r['offdiag_cells']})", pct(r["separation_cr_mean"]),
             _spread(r["heldout_cr"], ".1f", True), _spread(r["alpha_star"], "g", False), "yes" if r["any_separation"] else "no"]
            for r in rows]
    return header, body


def tally_brief(rows: Sequence[Mapping[str, Any]]) -> Table:
    """The tally in fewer columns (a terminal): regime counts as separation/resistant/collapse/non-diagnostic."""
    header = ["Pair", "Sep/res/coll/non-diag", "Off-diag %", "Sep CR %", "Held-out CR %", "alpha*"]
    body = [[f"{r['head']}/{r['suite']}", "/".join(str(r["regime_counts"][g.name]) for g in REGIMES),
             pct(r["offdiag_mean"]), pct(r["separation_cr_mean"]), _spread(r["heldout_cr"], ".1f", True),
             _spread(r["alpha_star"], "g", False)] for r in rows]
    return header, body


def study_matrices(panels: Sequence[tuple[str, Summary]], ncols: int) -> Figure | None:
    """Every pair's SR matrix (no-edit baseline as the top row, target cells outlined), one panel per pair,
    a row of panels per suite."""
    panels = [(t, s) for t, s in panels if s.rows]
    if not panels:
        return None
    nrows = -(-len(panels) // ncols)
    data = [F.heatmap_data(s) for _, s in panels]
    heights = [max(len(d[0]) + len(d[3]) for d in data[r * ncols:(r + 1) * ncols]) for r in range(nrows)]
    width = max(len(d[1]) for d in data)
    fig = F.new_figure(ncols * (2.6 + 0.42 * width), sum(1.2 + 0.3 * h for h in heights))
    grid = fig.add_gridspec(nrows, ncols, height_ratios=heights)
    for k, ((title, summary), (edits, tasks, values, ref_labels, refs)) in enumerate(zip(panels, data, strict=True)):
        ax = fig.add_subplot(grid[k // ncols, k % ncols])
        full = np.vstack([refs, values])
        image = ax.imshow(full, cmap=F.SR_CMAP, vmin=0.0, vmax=100.0, aspect="auto")
        F._annotate(ax, full, 6)
        ax.axhline(len(refs) - 0.5, color="black", linewidth=1.5)
        for i, r in enumerate(summary.rows, len(refs)):
            if r.target in tasks:
                ax.add_patch(Rectangle((tasks.index(r.target) - 0.5, i - 0.5), 1, 1, fill=False,
                                       edgecolor=F.TARGET_OUTLINE, linewidth=2))
        ax.set_xticks(range(len(tasks)), tasks, rotation=60, ha="right", fontsize=7)
        ax.set_yticks(range(len(full)), [*ref_labels, *edits], fontsize=7)
        ax.set_title(title, fontsize=9)
    fig.colorbar(image, ax=fig.axes, shrink=0.6, label="SR %")
    fig.suptitle("Target x control SR % per pair (top rows: the no-edit baseline, and theta_base where measured; "
                 "outlined: target cells)", fontsize=10)
    return fig


def _intro(study: Mapping[str, Any]) -> str:
    p = study["plan"]
    return (f"Heads {', '.join(p['heads'])} x suites {', '.join(p['suites'])} ({p['bank']} banks); {p['trials']} "
            f"trials per cell on init indices 0-{p['trials'] - 1}, held-out {p['heldout_trials']}; entries: "
            f"{', '.join(e.get('kind', '?') for e in p['entries'])}. Each pair's run directory holds its full report.")


def study_markdown(study: Mapping[str, Any], pairs: Sequence[tuple[dict[str, Any], Summary]], figure: bool,
                   sections: Sequence[Section] = ()) -> str:
    parts = [f"# tvaudit study: {study['name']}", "", _intro(study), "", "## Cross-architecture tally", "",
             markdown_table(tally_table(study["tally"])), "", TALLY_NOTE, "", "## Matrices side by side", ""]
    if figure:
        parts += ["![every pair's matrix](figures/study_matrices.png)", ""]
    for pair, s in pairs:
        parts += [f"### {pair['head']} / {pair['suite']} ([report]({pair['run_dir']}/report.md))", "",
                  markdown_table(matrix_table(s)), ""]
    parts += [section_markdown(s) for s in sections]
    parts += ["## Run", "", "```json", json.dumps(study["run"], indent=2), "```", ""]
    return "\n".join(parts)


def study_html(study: Mapping[str, Any], pairs: Sequence[tuple[dict[str, Any], Summary]], png: bytes | None,
               sections: Sequence[Section] = ()) -> str:
    parts = ["<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
             f"<title>tvaudit study {html.escape(study['name'])}</title><style>{CSS}</style></head><body>",
             f"<h1>tvaudit study: {html.escape(study['name'])}</h1>", f"<p>{html.escape(_intro(study))}</p>",
             "<h2>Cross-architecture tally</h2>", table_html(tally_table(study["tally"])),
             f"<p>{html.escape(TALLY_NOTE)}</p>"]
    if png is not None:
        parts += ["<h2>Matrices side by side</h2>", figure_html("matrices", png, "Every pair's target x control matrix.")]
    for pair, s in pairs:
        parts += [f"<h3>{html.escape(pair['head'])} / {html.escape(pair['suite'])} "
                  f"(<a href='{html.escape(pair['run_dir'])}/index.html'>report</a>)</h3>", table_html(matrix_table(s))]
    parts += [x for s in sections for x in (f"<h2>{html.escape(s.title)}</h2>", section_html(s, {}))]
    parts += ["<h2>Run</h2>", f"<pre>{html.escape(json.dumps(study['run'], indent=2))}</pre>", "</body></html>\n"]
    return "\n".join(parts)


def write_study_report(study_dir: str | Path, kind_sections: Callable[[list[tuple[str, Summary]]], list[Section]]
                       | None = None) -> Path:
    """report.md, figures/study_matrices.{png,pdf,svg} and index.html of a study directory; returns index.html.
    kind_sections: (pair title, summary) of every pair -> the entry kinds' sections (tables; audit.writer's
    study_sections). Everything is computed before anything is written."""
    study_dir = Path(study_dir)
    study, pairs = read_study(study_dir)
    titled = [(f"{p['head']} / {p['suite']}", s) for p, s in pairs]
    fig = study_matrices(titled, len(study["plan"]["heads"]))
    sections = kind_sections(titled) if kind_sections is not None else []
    files = render_figures({"study_matrices": fig})
    drawn = files["study_matrices"]
    markdown = study_markdown(study, pairs, drawn is not None, sections)
    page = study_html(study, pairs, drawn and drawn["png"], sections)
    write_figures(study_dir / "figures", files)
    write_atomic(study_dir / "report.md", markdown)
    return write_atomic(study_dir / "index.html", page)
