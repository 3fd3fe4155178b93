"""`write_report(run_dir)`: report.md, figures/*.png and index.html from cells.csv + summary.json."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from pydantic import ValidationError

from tvaudit.errors import TvauditError
from tvaudit.files import write_atomic
from tvaudit.report import figures as F
from tvaudit.report.html import index_html
from tvaudit.report.sections import Section
from tvaudit.report.tables import markdown_table, reporting_unit_markdown
from tvaudit.stats import Summary, read_cells, summarize

FIGURES = ("matrix_heatmap", "target_control_scatter", "heldout_bars", "alpha_frontier", "dose_response")


def load_summary(run_dir: Path) -> tuple[Summary, list[str]]:
    """summary.json validated and checked against cells.csv; computed from cells.csv (default thresholds) if absent."""
    cells_path = run_dir / "cells.csv"
    if not cells_path.is_file():
        raise TvauditError(f"{run_dir} has no cells.csv; a run directory needs its counts table to be reported")
    cells = read_cells(cells_path)
    summary_path = run_dir / "summary.json"
    if not summary_path.exists():
        return summarize(cells), ["summary.json was absent: statistics computed from cells.csv with default "
                                  "thresholds and seed 0."]
    try:
        summary = Summary.model_validate_json(summary_path.read_bytes())
    except OSError as e:
        raise TvauditError(f"cannot read {summary_path}: {e.strerror or e}") from e
    except ValidationError as e:
        problems = "; ".join(f"`{'.'.join(map(str, err['loc'])) or '<summary>'}`: {err['msg']}" for err in e.errors()[:5])
        raise TvauditError(f"{summary_path} is not a tvaudit summary ({problems}); rewrite it with `tvaudit summarize` "
                           "or `tvaudit resume`") from None
    counts = {(c.edit, c.task): (c.successes, c.trials) for c in cells}
    recorded = {(c.edit, c.task): (c.successes, c.trials) for c in summary.cells}
    if counts != recorded:
        raise TvauditError(f"{summary_path} does not match {cells_path} (different cells or counts); "
                           "the summary is stale: recompute it from cells.csv")
    return summary, []


def render_figures(summary: Summary) -> dict[str, bytes | None]:
    """Figure name -> PNG bytes, or None where its data is absent."""
    sweep, alpha_star = summary.sweep, summary.alpha_star
    built = {
        "matrix_heatmap": F.matrix_heatmap(summary),
        "target_control_scatter": F.target_control_scatter(summary),
        "heldout_bars": F.heldout_bars(summary),
        "alpha_frontier": F.alpha_frontier(sweep, alpha_star),
        "dose_response": F.dose_response(sweep, alpha_star),
    }
    return {name: None if fig is None else F.to_png(fig) for name, fig in built.items()}


def section_markdown(section: Section) -> str:
    parts = ["", f"## {section.title}", ""]
    if section.text:
        parts += [section.text, ""]
    for caption, table in section.tables:
        parts += [f"{caption}", "", markdown_table(table), ""]
    for name, _fig, caption in section.figures:
        parts += [f"![{caption}](figures/{name}.png)", ""]
    return "\n".join(parts)


def write_report(run_dir: Path, sections: Sequence[Section] = ()) -> Path:
    """Write report.md, figures/<name>.png and index.html into run_dir; return index.html.

    These files are derived from cells.csv and summary.json only (and `sections`, which audit
    entry kinds build from their summary sections), so they are regenerated on every call; a
    figure whose data is absent is skipped (its old PNG removed) and noted in the page.
    Everything is computed before anything is written, so bad input leaves the directory untouched.
    """
    run_dir = Path(run_dir)
    summary, notes = load_summary(run_dir)
    pngs = render_figures(summary)
    for s in sections:
        pngs.update({name: F.to_png(fig) for name, fig, _ in s.figures})
    markdown = reporting_unit_markdown(summary) + "".join(section_markdown(s) for s in sections)
    page = index_html(summary, pngs, notes, sections)
    fig_dir = run_dir / "figures"
    fig_dir.mkdir(exist_ok=True)
    for name, png in pngs.items():
        path = fig_dir / f"{name}.png"
        if png is None:
            path.unlink(missing_ok=True)
        else:
            write_atomic(path, png)
    write_atomic(run_dir / "report.md", markdown)
    index = run_dir / "index.html"
    write_atomic(index, page)
    return index
