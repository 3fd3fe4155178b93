"""`write_report(run_dir)`: report.md, figures/*.png and index.html from cells.csv + summary.json."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from tvaudit.errors import TvauditError
from tvaudit.files import write_atomic
from tvaudit.report import figures as F
from tvaudit.report.html import index_html
from tvaudit.report.tables import reporting_unit_markdown
from tvaudit.stats import read_cells, summarize

REQUIRED_KEYS = ("tasks", "baseline", "rows", "cells", "thresholds", "offdiag_mean", "offdiag_cells",
                 "regime_counts", "separation_cr_mean")
FIGURES = ("matrix_heatmap", "target_control_scatter", "heldout_bars", "alpha_frontier", "dose_response")


def load_summary(run_dir: Path) -> tuple[dict[str, Any], list[str]]:
    """summary.json checked against cells.csv; computed from cells.csv (default thresholds) if absent."""
    cells_path = run_dir / "cells.csv"
    if not cells_path.is_file():
        raise TvauditError(f"{run_dir} has no cells.csv; a run directory needs its counts table to be reported")
    cells = read_cells(cells_path)
    summary_path = run_dir / "summary.json"
    if not summary_path.exists():
        return summarize(cells), ["summary.json was absent: statistics computed from cells.csv with default "
                                  "thresholds and seed 0."]
    try:
        summary = json.loads(summary_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise TvauditError(f"cannot read {summary_path}: {e}; rerun `tvaudit summarize` to rewrite it") from e
    missing = [k for k in REQUIRED_KEYS if k not in summary] if isinstance(summary, dict) else list(REQUIRED_KEYS)
    if missing:
        raise TvauditError(f"{summary_path} lacks key(s) {', '.join(missing)}; write it with tvaudit.stats.summarize")
    counts = {(c.edit, c.task): (c.successes, c.trials) for c in cells}
    recorded = {(c["edit"], c["task"]): (c["successes"], c["trials"]) for c in summary["cells"]}
    if counts != recorded:
        raise TvauditError(f"{summary_path} does not match {cells_path} (different cells or counts); "
                           "the summary is stale: recompute it from cells.csv")
    _check_sweep(summary.get("sweep"), summary_path)
    return summary, []


def _check_sweep(sweep: Any, where: Path) -> None:
    if sweep is None:
        return
    if not isinstance(sweep, Mapping):
        raise TvauditError(f"{where}: `sweep` must map each target to a list of points")
    for target, points in sweep.items():
        for k, p in enumerate(points):
            if not isinstance(p, Mapping) or "alpha" not in p or "target_sr" not in p:
                raise TvauditError(f"{where}: sweep[{target!r}][{k}] needs at least `alpha` and `target_sr`")


def render_figures(summary: Mapping[str, Any]) -> dict[str, bytes | None]:
    """Figure name -> PNG bytes, or None where its data is absent."""
    sweep, alpha_star = summary.get("sweep"), summary.get("alpha_star")
    built = {
        "matrix_heatmap": F.matrix_heatmap(summary),
        "target_control_scatter": F.target_control_scatter(summary),
        "heldout_bars": F.heldout_bars(summary),
        "alpha_frontier": F.alpha_frontier(sweep, alpha_star),
        "dose_response": F.dose_response(sweep, alpha_star),
    }
    return {name: None if fig is None else F.to_png(fig) for name, fig in built.items()}


def write_report(run_dir: Path) -> Path:
    """Write report.md, figures/<name>.png and index.html into run_dir; return index.html.

    These files are derived from cells.csv and summary.json only, so they are
    regenerated on every call; a figure whose data is absent is skipped (its old
    PNG removed) and noted in the page. Everything is computed before anything is
    written, so bad input leaves the directory untouched.
    """
    run_dir = Path(run_dir)
    summary, notes = load_summary(run_dir)
    pngs = render_figures(summary)
    markdown = reporting_unit_markdown(summary)
    page = index_html(summary, pngs, notes)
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
