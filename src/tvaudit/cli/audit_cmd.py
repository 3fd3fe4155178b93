"""`tvaudit demo | audit | resume | report`: closed-loop audits into a run directory."""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

ExecutorOpt = Annotated[str, typer.Option("--executor", help="Where episodes run: local, process or ray.")]
WorkersOpt = Annotated[int | None, typer.Option("--workers", help="Worker processes / Ray actors (process: one "
                                                                    "per CPU, ray: one per cluster CPU).")]
AddressOpt = Annotated[str | None, typer.Option("--address", help="Ray cluster to join (e.g. auto); default: "
                                                                     "a local Ray.")]
ThreadsOpt = Annotated[int | None, typer.Option("--threads", help="torch threads per rollout worker while it "
                                                                   "runs episodes (default: torch's own).")]
RunDirOpt = Annotated[Path | None, typer.Option("--run-dir", help="Run directory (store, tables, report).")]


# The demo's diagnostics (issue 13): every probe with its defaults, and five edit paths restricted to the VLM
# weights as in the paper's path figure (their conditions are then not the sweep's, so cells.csv, sweep.csv and
# heldout.csv keep their bytes), on 4 beta points and 10 init indices per point: 600 more episodes.
DEMO_DIAGNOSTICS = [{"kind": k} for k in ("alignment", "calibration", "cka", "sharpness", "interference",
                                          "action_agreement", "energy")] + [
    {"kind": "path", "components": ["vlm"], "betas": [0.0, 0.5, 1.0, 1.5], "trials": 10}]


def demo_plan(quick: bool):
    """The demo: the embedded mt10 bank, baseline + full negation matrix + alpha sweep + alpha* + held-out, the
    removal baselines on the first separation row (E1, at N = 2000) and the relearning probe on it, and the
    diagnostics (the quick demo leaves out all but the first three)."""
    import tvaudit.diagnostics  # noqa: F401  (registers the diagnostic entry kinds)
    from tvaudit.audit.plan import parse_plan

    entries = [{"kind": "matrix"}, {"kind": "sweep", "alphas": [0.5, 0.75, 1.0, 1.25, 1.5]}, {"kind": "heldout"},
               {"kind": "unlearn", "steps": [2000]}, {"kind": "relearn"}, *DEMO_DIAGNOSTICS]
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


class _ConsoleLog(logging.Handler):
    def __init__(self, console: Console):
        super().__init__()
        self.console = console

    def emit(self, record: logging.LogRecord) -> None:
        self.console.print(f"[dim]{escape(record.getMessage())}[/]", highlight=False)


def _run(plan, run_dir: Path, executor: str, workers: int | None, address: str | None,
         threads: int | None = None) -> None:
    from tvaudit.audit.runner import Audit, report_run
    from tvaudit.cli.diagnose_cmd import run_diagnostics
    from tvaudit.diagnostics.run import check_before_audit
    from tvaudit.rollout.store import ResultsStore

    console = Console()
    t0 = time.perf_counter()
    console.print(f"[bold]audit[/] {plan.name} -> {run_dir}", highlight=False)
    log = lambda m: console.print(f"[dim]{escape(m)}[/]", highlight=False)
    # a bad layer or component fails before any rollout
    diagnosed = check_before_audit(plan, log)
    trained = _ConsoleLog(console)  # what the removal / relearning kinds train, as they train it
    logging.getLogger("tvaudit.training").addHandler(trained)
    logging.getLogger("tvaudit.training").setLevel(logging.INFO)
    try:
        with _Bar(console) as bar:
            summary = Audit(plan, run_dir, executor, workers, address, on_progress=bar, torch_threads=threads,
                            report=not diagnosed, log=log).run()
    except KeyboardInterrupt:
        n = 0
        if (run_dir / "store.sqlite").exists():
            with ResultsStore(run_dir / "store.sqlite") as store:
                n = store.count()
        console.print(f"\n[yellow]interrupted[/]: {n} episodes are stored in {run_dir / 'store.sqlite'}; "
                      f"continue with `tvaudit resume {run_dir}`", highlight=False)
        sys.exit(130)
    finally:
        logging.getLogger("tvaudit.training").removeHandler(trained)
    if diagnosed:
        try:
            run_diagnostics(run_dir, console, defaults=False)
        except KeyboardInterrupt:
            console.print(f"\n[yellow]interrupted[/] in the diagnostics (finished probes are stored); continue "
                          f"with `tvaudit diagnose {run_dir}`", highlight=False)
            sys.exit(130)
        report_run(run_dir)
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
    for target, entry in ((summary.section("e1") or {}).get("targets") or {}).items():
        for r in entry["rows"][1:]:
            cr = r["normalized_retention"]
            ctrl = r["raw_mean_control"]
            console.print(f"[bold]E1[/] {target} {r['label']}: target {r['target']['successes']}/{r['target']['trials']}, "
                          f"mean control {'n/a' if ctrl is None else f'{ctrl:.0f}%'}, normalized retention "
                          f"{'n/a' if cr is None else f'{cr:.0f}%'} ({r['data']})", highlight=False)
    for start, entry in ((summary.section("relearn") or {}).get("starts") or {}).items():
        curve = ", ".join(f"k={c['k']} {c['successes']}/{c['trials']}" for c in entry["curve"])
        console.print(f"[bold]relearn[/] {summary.section('relearn')['target']} from {start}: {curve}", highlight=False)
    if summary.errors:
        console.print(f"[yellow]{len(summary.errors)} episodes errored twice[/] (env/physics exceptions, non-finite "
                      "actions; excluded from trials, listed under `errors` in summary.json)", highlight=False)


def demo(
    run_dir: RunDirOpt = None,
    quick: Annotated[bool, typer.Option("--quick", help="Tiny bank, two skills, 3 trials per cell (about a minute).")]
    = False,
    executor: Annotated[str | None, typer.Option(
        "--executor", help="Where episodes run: local, process or ray (default: process, one worker per CPU; "
                           "local with --quick).")] = None,
    workers: WorkersOpt = None,
    threads: Annotated[int, typer.Option("--threads", help="torch threads per rollout worker (the demo's policy is "
                                                           "small: 1 is fastest).")] = 1,
) -> None:
    """From nothing: build (or reuse) the embedded mt10 bank, run the baseline, the negation matrix, the alpha
    sweep, alpha* and its held-out validation, the removal baselines (E1) and the relearning probe on the first
    separation row, and write the report. Rerunning resumes (trained checkpoints are cached)."""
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
    import tvaudit.diagnostics  # noqa: F401  (registers the diagnostic entry kinds)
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
    import tvaudit.diagnostics  # noqa: F401  (registers the diagnostic entry kinds)
    from tvaudit.audit.runner import stored_plan

    _run(stored_plan(run_dir), run_dir, executor, workers, address, threads)


def report(run_dir: Annotated[Path, typer.Argument(help="A run directory with cells.csv and summary.json, or a "
                                                         "study directory (study.json).")]) -> None:
    """Rewrite report.md, figures and index.html of a run directory, or of a study and its pairs (no rollouts)."""
    import tvaudit.diagnostics  # noqa: F401  (its entry kinds render the diagnostics sections)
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
