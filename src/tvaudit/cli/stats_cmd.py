"""`tvaudit summarize`: statistics and the minimum reporting unit from a counts table."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Optional

import typer
from pydantic import ValidationError
from rich.console import Console

from tvaudit.cli.help import STATS
from tvaudit.cli.terminal import print_summary
from tvaudit.errors import TvauditError
from tvaudit.files import check_output, write_atomic
from tvaudit.provenance import file_sha256, package_versions
from tvaudit.stats.taxonomy import Thresholds


def summarize_cmd(
    cells_csv: Annotated[Path, typer.Argument(help="Counts table: edit,target,task,successes,trials.")],
    json_out: Annotated[Optional[Path], typer.Option(
        "--json", help="Write the summary JSON here; `-` prints it to stdout instead of the tables.")] = None,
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
    from tvaudit.report import tables, write_report  # here, not at start-up: matplotlib, scipy, statsmodels
    from tvaudit.stats import read_cells, summarize, write_cells

    to_stdout = json_out == Path("-")
    outputs = [p for p in (None if to_stdout else json_out, markdown) if p is not None]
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
        "finished": time.time(),
    }})
    console = Console(stderr=to_stdout)
    text = json.dumps(summary.to_json(), indent=2) + "\n"
    if to_stdout:
        typer.echo(text, nl=False)
    else:
        print_summary(summary, console)
    if json_out is not None and not to_stdout:
        write_atomic(json_out, text)
    if markdown is not None:
        write_atomic(markdown, tables.reporting_unit_markdown(summary))
    if report_dir is not None:
        write_cells(cells, report_dir / "cells.csv", force=force)
        write_atomic(report_dir / "summary.json", text)
        console.print(f"report: {write_report(report_dir)}")


def register(app: typer.Typer) -> None:
    """Add this area's commands to the main app."""
    app.command("summarize", rich_help_panel=STATS)(summarize_cmd)
