"""`tvaudit demo | audit | resume | report`: closed-loop audits into a run directory."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

ExecutorOpt = Annotated[str, typer.Option("--executor", help="Where episodes run: local, process or ray.")]
WorkersOpt = Annotated[Optional[int], typer.Option("--workers", help="Worker processes / Ray actors (process: one "
                                                                    "per CPU, ray: one per cluster CPU).")]
AddressOpt = Annotated[Optional[str], typer.Option("--address", help="Ray cluster to join (e.g. auto); default: "
                                                                     "a local Ray.")]
ThreadsOpt = Annotated[Optional[int], typer.Option("--threads", help="torch threads per rollout worker while it "
                                                                   "runs episodes (default: torch's own).")]
RunDirOpt = Annotated[Optional[Path], typer.Option("--run-dir", help="Run directory (store, tables, report).")]


def demo_plan(quick: bool):
    """The demo: the embedded mt10 bank, baseline + full negation matrix + alpha sweep + alpha* + held-out."""
    from tvaudit.audit.plan import parse_plan

    entries = [{"kind": "matrix"}, {"kind": "sweep", "alphas": [0.5, 0.75, 1.0, 1.25, 1.5]}, {"kind": "heldout"}]
    if quick:
        return parse_plan({"name": "demo-quick", "suite": "mt10", "bank": {"config": "tiny"}, "trials": 3,
                           "heldout_trials": 3, "entries": [{"kind": "matrix"},
                                                            {"kind": "sweep", "alphas": [0.5, 1.0, 1.5]},
                                                            {"kind": "heldout"}]}, "demo --quick")
    return parse_plan({"name": "demo", "suite": "mt10", "bank": {"config": "default"}, "trials": 20,
                       "heldout_trials": 20, "entries": entries}, "demo")


class _Bar:
    """A rich progress bar per phase: episodes done / to do, success so far, ETA."""

    def __init__(self, console: Console):
        self.console = console
        self.progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("success {task.fields[sr]}"), TextColumn("errors {task.fields[err]}"),
                                 TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(), console=console)
        self.tasks: dict[str, int] = {}

    def __call__(self, phase: str, p) -> None:
        todo = p.total - p.skipped
        if phase not in self.tasks:
            note = f" ({p.skipped} already stored)" if p.skipped else ""
            self.tasks[phase] = self.progress.add_task(phase + note, total=max(todo, 1), sr="-", err=0)
        sr = f"{100.0 * p.successes / p.done:.0f}%" if p.done else "-"
        self.progress.update(self.tasks[phase], completed=p.done if todo else 1, sr=sr, err=p.errors)

    def __enter__(self):
        self.progress.start()
        return self

    def __exit__(self, *exc):
        self.progress.stop()


def _run(plan, run_dir: Path, executor: str, workers: int | None, address: str | None,
         threads: int | None = None) -> None:
    from tvaudit.audit.runner import Audit
    from tvaudit.rollout.store import ResultsStore

    console = Console()
    t0 = time.perf_counter()
    console.print(f"[bold]audit[/] {plan.name} -> {run_dir}", highlight=False)
    try:
        with _Bar(console) as bar:
            summary = Audit(plan, run_dir, executor, workers, address, on_progress=bar, torch_threads=threads,
                            log=lambda m: console.print(f"[dim]{escape(m)}[/]", highlight=False)).run()
    except KeyboardInterrupt:
        n = 0
        if (run_dir / "store.sqlite").exists():
            with ResultsStore(run_dir / "store.sqlite") as store:
                n = store.count()
        console.print(f"\n[yellow]interrupted[/]: {n} episodes are stored in {run_dir / 'store.sqlite'}; "
                      f"continue with `tvaudit resume {run_dir}`", highlight=False)
        sys.exit(130)
    _print_final(summary, console)
    console.print(f"done in {time.perf_counter() - t0:.0f} s; report: {run_dir / 'index.html'}", highlight=False)


def _print_final(summary, console: Console) -> None:
    from tvaudit.cli.stats_cmd import print_summary

    print_summary(summary, console)
    if summary.alpha_star:
        console.print("[bold]alpha*:[/] " + ", ".join(f"{t} {a:g}" for t, a in summary.alpha_star.items()),
                      highlight=False)
    for r in summary.heldout:
        cr = r.normalized_retention
        console.print(f"[bold]held-out[/] {r.edit}: target {r.target_sr:.0f}%, normalized control retention "
                      f"{'n/a' if cr is None else f'{cr:.0f}%'}, worst control {r.worst_control:.0f}%",
                      highlight=False)
    if summary.errors:
        console.print(f"[yellow]{len(summary.errors)} episodes errored twice[/] (env/physics exceptions, non-finite "
                      "actions; excluded from trials, listed under `errors` in summary.json)", highlight=False)


def demo(
    run_dir: RunDirOpt = None,
    quick: Annotated[bool, typer.Option("--quick", help="Tiny bank, two skills, 3 trials per cell (about a minute).")]
    = False,
    executor: Annotated[Optional[str], typer.Option(
        "--executor", help="Where episodes run: local, process or ray (default: process, one worker per CPU; "
                           "local with --quick).")] = None,
    workers: WorkersOpt = None,
    threads: Annotated[int, typer.Option("--threads", help="torch threads per rollout worker (the demo's policy is "
                                                           "small: 1 is fastest).")] = 1,
) -> None:
    """From nothing: build (or reuse) the embedded mt10 bank, run the baseline, the negation matrix, the alpha
    sweep, alpha* and its held-out validation, and write the report. Rerunning resumes."""
    from tvaudit.paths import cache_dir

    run_dir = run_dir or cache_dir() / "runs" / ("demo-quick" if quick else "demo")
    # the audit is simulator-bound and its episodes independent: one process per core (the results are the same)
    executor = executor or ("local" if quick else "process")
    _run(demo_plan(quick), run_dir, executor, workers, None, threads)


def audit(
    plan_file: Annotated[Path, typer.Argument(help="Audit plan (YAML).")],
    run_dir: RunDirOpt = None,
    executor: ExecutorOpt = "local",
    workers: WorkersOpt = None,
    address: AddressOpt = None,
    threads: ThreadsOpt = None,
) -> None:
    """Run an audit plan; a run directory that already holds this plan is resumed."""
    from tvaudit.audit.plan import load_plan
    from tvaudit.paths import cache_dir

    plan = load_plan(plan_file)
    _run(plan, run_dir or cache_dir() / "runs" / plan.name, executor, workers, address, threads)


def resume(
    run_dir: Annotated[Path, typer.Argument(help="A run directory made by `tvaudit audit` or `tvaudit demo`.")],
    executor: ExecutorOpt = "local",
    workers: WorkersOpt = None,
    address: AddressOpt = None,
    threads: ThreadsOpt = None,
) -> None:
    """Finish an interrupted run: roll out only the episodes its store lacks, then rewrite the outputs."""
    from tvaudit.audit.runner import stored_plan

    _run(stored_plan(run_dir), run_dir, executor, workers, address, threads)


def report(run_dir: Annotated[Path, typer.Argument(help="A run directory with cells.csv and summary.json, or a "
                                                         "study directory (study.json).")]) -> None:
    """Rewrite report.md, figures and index.html of a run directory, or of a study and its pairs (no rollouts)."""
    from tvaudit.audit.runner import report_run
    from tvaudit.audit.study import STUDY_JSON, report_study

    page = report_study(run_dir) if (run_dir / STUDY_JSON).exists() else report_run(run_dir)
    Console().print(f"report: {page}", highlight=False)


def register(app: typer.Typer) -> None:
    """Add this area's commands to the main app."""
    app.command("demo")(demo)
    app.command("audit")(audit)
    app.command("resume")(resume)
    app.command("report")(report)
