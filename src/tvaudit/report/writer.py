"""`write_report(run_dir)`: report.md, figures/*.{png,pdf,svg} and index.html from cells.csv + summary.json
(and the rendered clips a run directory holds, clips/clips.json)."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

from matplotlib.figure import Figure
from pydantic import ValidationError

from tvaudit.errors import TvauditError
from tvaudit.files import write_atomic
from tvaudit.report import figures as F
from tvaudit.report.html import Clip, index_html
from tvaudit.report.sections import Section
from tvaudit.report.tables import markdown_table, reporting_unit_markdown, run_facts
from tvaudit.rundir import CELLS, FIGURES_DIR, INDEX, REPORT, SUMMARY
from tvaudit.stats import Summary, read_cells, summarize

FIGURES = ("matrix_heatmap", "target_control_scatter", "heldout_chart", "alpha_frontier", "dose_response")
CLIPS = Path("clips") / "clips.json"  # [{"file": "<name>.mp4", "caption": ...}, ...], written with the clips


def load_summary(run_dir: Path) -> tuple[Summary, list[str]]:
    """summary.json validated and checked against cells.csv; computed from cells.csv (default thresholds) if absent."""
    cells_path = run_dir / CELLS
    if not cells_path.is_file():
        raise TvauditError(f"{run_dir} has no cells.csv; a run directory needs its counts table to be reported")
    cells = read_cells(cells_path)
    summary_path = run_dir / SUMMARY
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


def build_figures(summary: Summary, sections: Sequence[Section] = ()) -> dict[str, object | None]:
    """Figure name -> matplotlib Figure, or None where its data is absent; the sections' figures included."""
    sweep, alpha_star = summary.sweep, summary.alpha_star
    built = {
        "matrix_heatmap": F.matrix_heatmap(summary),
        "target_control_scatter": F.target_control_scatter(summary),
        "heldout_chart": F.heldout_chart(summary),
        "alpha_frontier": F.alpha_frontier(sweep, alpha_star),
        "dose_response": F.dose_response(sweep, alpha_star),
    }
    for s in sections:
        built.update({name: fig for name, fig, _ in s.figures})
    return built


def load_clips(run_dir: Path) -> list[Clip]:
    """The clips listed in run_dir/clips/clips.json (none if it is absent)."""
    index = run_dir / CLIPS
    if not index.exists():
        return []
    try:
        entries = json.loads(index.read_text())
        return [Clip(e["caption"], (index.parent / e["file"]).read_bytes()) for e in entries]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise TvauditError(f"{index}: unreadable clip index ({e}); render the clips again with "
                           f"`tvaudit report {run_dir} --clips`") from None


def section_markdown(section: Section) -> str:
    parts = ["", f"## {section.title}", ""]
    if section.text:
        parts += [section.text, ""]
    for caption, table in section.tables:
        parts += [f"{caption}", "", markdown_table(table), ""]
    for name, _fig, caption in section.figures:
        parts += [_figure_markdown(name, caption), ""]
    return "\n".join(parts)


def _figure_markdown(name: str, caption: str) -> str:
    return f"![{caption}](figures/{name}.png)  \n{caption} ([PDF](figures/{name}.pdf), [SVG](figures/{name}.svg))"


def report_markdown(summary: Summary, drawn: Sequence[str], sections: Sequence[Section]) -> str:
    """The title, what was audited, the minimum reporting unit and its tables, the figures (linked), the sections."""
    name = ((summary.run or {}).get("plan") or {}).get("name")
    facts = "\n".join(f"- **{k}:** {v}" for k, v in run_facts(summary))
    figures = "".join(f"\n{_figure_markdown(n, n.replace('_', ' '))}\n" for n in FIGURES if n in drawn)
    return (f"# {'tvaudit audit: ' + name if name else 'tvaudit report'}\n\n{facts}\n\n"
            + reporting_unit_markdown(summary) + ("\n## Figures\n" + figures if figures else "")
            + "".join(section_markdown(s) for s in sections))


def render_figures(built: Mapping[str, Figure | None]) -> dict[str, dict[str, bytes] | None]:
    """Figure name -> its bytes in every format (FORMATS), or None where it was not drawn."""
    return {name: None if fig is None else {fmt: F.save(fig, fmt) for fmt in F.FORMATS} for name, fig in built.items()}


def write_figures(fig_dir: Path, files: Mapping[str, Mapping[str, bytes] | None]) -> None:
    """figures/<name>.<fmt> for every rendered figure; a figure not drawn has its old files removed."""
    fig_dir.mkdir(parents=True, exist_ok=True)
    for name, out in files.items():
        for fmt in F.FORMATS:
            path = fig_dir / f"{name}.{fmt}"
            if out is None:
                path.unlink(missing_ok=True)
            else:
                write_atomic(path, out[fmt])


def write_report(run_dir: Path, sections: Sequence[Section] = ()) -> Path:
    """Write report.md, figures/<name>.{png,pdf,svg} and index.html into run_dir; return index.html.

    These files are derived from cells.csv and summary.json only (and `sections`, which audit
    entry kinds build from their summary sections, and the clips listed in clips/clips.json), so
    they are regenerated on every call; a figure whose data is absent is skipped (its old files
    removed). Everything is computed before anything is written, so bad input leaves the
    directory untouched.
    """
    run_dir = Path(run_dir)
    summary, notes = load_summary(run_dir)
    clips = load_clips(run_dir)
    files = render_figures(build_figures(summary, sections))
    drawn = [name for name, out in files.items() if out is not None]
    markdown = report_markdown(summary, drawn, sections)
    page = index_html(summary, {name: out and out["png"] for name, out in files.items()}, notes, sections, clips)
    write_figures(run_dir / FIGURES_DIR, files)
    write_atomic(run_dir / REPORT, markdown)
    index = run_dir / INDEX
    write_atomic(index, page)
    return index
