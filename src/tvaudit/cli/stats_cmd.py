"""`tvaudit summarize`: statistics and the minimum reporting unit from a counts table."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer
from pydantic import ValidationError
from rich.console import Console
from rich.table import Table

from tvaudit.errors import TvauditError
from tvaudit.files import check_output, write_atomic
from tvaudit.provenance import file_sha256, package_versions
from tvaudit.report import tables, write_report
from tvaudit.stats import Summary, Thresholds, read_cells, summarize, write_cells
from tvaudit.stats.taxonomy import REGIMES

_REGIME_STYLE = {r.label: r.color for r in REGIMES}


def _rich(table: tables.Table, title: str, regime_column: int | None = None) -> Table:
    header, body = table
    out = Table(title=title, title_justify="left")
    for name in header:
        out.add_column(name, justify="left" if name in ("Edit", "Target", "Regime", "Edit \\ task") else "right")
    for line in body:
        line = [f"[bold]{cell[2:-2]}[/]" if cell.startswith("**") else cell for cell in line]
        if regime_column is not None and line[regime_column] in _REGIME_STYLE:
            style = _REGIME_STYLE[line[regime_column]]
            line[regime_column] = f"[{style}]{line[regime_column]}[/]"
        out.add_row(*line)
    return out


def print_summary(summary: Summary, console: Console) -> None:
    """The minimum reporting unit, the matrix and the aggregates, as rich tables."""
    unit = tables.unit_table(summary.rows)
    console.print(_rich(unit, "Minimum reporting unit", regime_column=len(unit[0]) - 1))
    console.print(_rich(tables.matrix_table(summary), "Target x control matrix (x/n)"))
    for label, value in tables.aggregates(summary):
        console.print(f"[bold]{label}:[/] {value}", highlight=False)


def summarize_cmd(
    cells_csv: Annotated[Path, typer.Argument(help="Counts table: edit,target,task,successes,trials.")],
    json_out: Annotated[Optional[Path], typer.Option("--json", help="Write the summary JSON here.")] = None,
    suppressed: Annotated[float, typer.Option(help="Target suppressed iff its SR <= this (percent).")]
    = Thresholds().suppressed,
    separation: Annotated[float, typer.Option(help="Separation iff suppressed and raw mean control >= this.")]
    = Thresholds().separation,
    floor: Annotated[float, typer.Option(help="Rows whose target baseline is below this are non-diagnostic.")]
    = Thresholds().floor,
    markdown: Annotated[Optional[Path], typer.Option(help="Write the minimum reporting unit as markdown.")] = None,
    report_dir: Annotated[Optional[Path], typer.Option(
        help="Also write a full report (cells.csv, summary.json, figures, index.html) into this folder.")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the row bootstrap.")] = 0,
    n_bootstrap: Annotated[int, typer.Option(help="Row-bootstrap resamples.")] = 100_000,
    force: Annotated[bool, typer.Option(help="Overwrite existing outputs.")] = False,
) -> None:
    """Compute intervals, retention, selectivity, regimes and paired tests from a counts table."""
    outputs = [p for p in (json_out, markdown) if p is not None]
    if report_dir is not None:
        if report_dir.exists() and not report_dir.is_dir():
            raise TvauditError(f"--report-dir {report_dir} is a file; give a directory")
        outputs += [report_dir / "cells.csv", report_dir / "summary.json"]
    for p in outputs:  # the counts table is no output: overwriting it would also falsify its recorded hash
        check_output(p, force=force, inputs=[cells_csv], create_parents=True)
    if n_bootstrap < 1:
        raise TvauditError(f"--n-bootstrap must be >= 1, got {n_bootstrap}")
    try:
        thresholds = Thresholds(suppressed=suppressed, separation=separation, floor=floor)
    except ValidationError as e:
        raise TvauditError("; ".join(err["msg"].removeprefix("Value error, ") for err in e.errors())) from None
    cells = read_cells(cells_csv)  # first: a missing or unreadable table is a clear error
    inputs = {cells_csv.name: file_sha256(cells_csv)}  # before anything is written
    summary = summarize(cells, thresholds=thresholds, seed=seed, n_bootstrap=n_bootstrap)
    summary = summary.model_copy(update={"run": {
        "command": "tvaudit summarize",
        "seed": seed,
        "n_bootstrap": n_bootstrap,
        "inputs": inputs,
        "packages": package_versions(),
    }})
    console = Console()
    print_summary(summary, console)
    text = json.dumps(summary.to_json(), indent=2) + "\n"
    if json_out is not None:
        write_atomic(json_out, text)
    if markdown is not None:
        write_atomic(markdown, tables.reporting_unit_markdown(summary))
    if report_dir is not None:
        write_cells(cells, report_dir / "cells.csv", force=force)
        write_atomic(report_dir / "summary.json", text)
        console.print(f"report: {write_report(report_dir)}")


def register(app: typer.Typer) -> None:
    """Add this area's commands to the main app."""
    app.command("summarize")(summarize_cmd)
