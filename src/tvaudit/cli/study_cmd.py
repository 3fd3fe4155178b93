"""`tvaudit study`: the audit for every (head, suite) pair of a study plan, and the combined report."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console

from tvaudit.cli.audit_cmd import ThreadsOpt, WorkersOpt, dim_log
from tvaudit.cli.help import AUDIT
from tvaudit.cli.progress import RoundProgress


def study(
    plan_file: Annotated[Optional[Path], typer.Argument(
        help="Study plan (YAML: heads, suites, bank, trials, entries ...); default: heads l1, discrete, flow x suites "
             "mt10, button with matrix, sweep, heldout, seeds and rank.")] = None,
    study_dir: Annotated[Optional[Path], typer.Option(
        "--study-dir", help="Study directory (one run directory per pair, study.json, the combined report); default: "
                            "the cache's runs/<name>.")] = None,
    executor: Annotated[str, typer.Option("--executor", help="Where episodes run: local, process or ray.")] = "process",
    workers: WorkersOpt = None,
    threads: ThreadsOpt = 1,
) -> None:
    """The same audit for every (head, suite) pair of a study, and one combined report. Rerunning resumes.

    Builds (or reuses) each pair's bank and expert variants, audits every pair, and writes study.json and the
    combined report: the tally, the matrices side by side, the seed and rank probes.
    """
    from tvaudit.audit.study import Study, StudyPlan, load_study
    from tvaudit.cli.terminal import plain_table
    from tvaudit.paths import cache_dir
    from tvaudit.report.study import tally_brief

    plan = load_study(plan_file) if plan_file is not None else Study(StudyPlan(), "default study")
    study_dir = study_dir or cache_dir() / "runs" / plan.plan.name
    console = Console()
    t0 = time.perf_counter()
    console.print(f"[bold]study[/] {plan.plan.name}: {len(plan.pairs)} pairs -> {study_dir}", highlight=False)
    progress = RoundProgress(console)
    try:
        record = plan.run(study_dir, executor, workers, threads, on_progress=progress,
                          log=dim_log(console))
    except KeyboardInterrupt:
        progress.close()
        console.print(f"\n[yellow]interrupted[/]: every finished episode is stored under {study_dir}; rerun the same "
                      "command to resume", highlight=False)
        sys.exit(130)
    console.print(plain_table(tally_brief(record["tally"]), "Cross-architecture tally (full table in the report)"))
    console.print(f"done in {time.perf_counter() - t0:.0f} s; report: {study_dir / 'index.html'}", highlight=False)


def register(app: typer.Typer) -> None:
    app.command("study", rich_help_panel=AUDIT)(study)
