"""`tvaudit demo | audit | resume | report`: closed-loop audits into a run directory.

Results go to stdout (the row tables, or summary.json with --json), progress and logs to stderr,
so `tvaudit audit plan.yaml --json > summary.json` keeps a clean file and still shows progress.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape

from tvaudit.cli.help import AUDIT

ExecutorOpt = Annotated[str | None, typer.Option(
    "--executor", help="Where episodes run: local, process or ray. Default: process (one worker per CPU) for a "
                       "bank or checkpoints, local for a custom runtime (a served policy takes one worker per server).")]
WorkersOpt = Annotated[int | None, typer.Option("--workers", help="Worker processes / Ray actors (process: one "
                                                                    "per CPU, ray: one per cluster CPU).")]
AddressOpt = Annotated[str | None, typer.Option("--address", help="Ray cluster to join (e.g. auto); default: "
                                                                     "a local Ray.")]
ThreadsOpt = Annotated[int, typer.Option("--threads", help="torch threads per rollout worker while it runs episodes "
                                                           "(the embedded policy is small: 1 is fastest).")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print summary.json to stdout instead of the tables.")]
ClipsOpt = Annotated[bool, typer.Option("--clips", help="Also replay and render a few stored episodes (the best "
                                                       "separating target: baseline, edited, worst control) into "
                                                       "the report (clips/).")]


# The demo's diagnostics: every probe with its defaults, and five edit paths restricted to the VLM
# weights as in the paper's path figure (their conditions are then not the sweep's, so cells.csv, sweep.csv and
# heldout.csv keep their bytes), on 4 beta points and 10 init indices per point: 600 more episodes.
DEMO_DIAGNOSTICS = [{"kind": k} for k in ("alignment", "calibration", "cka", "sharpness", "interference",
                                          "action_agreement", "energy")] + [
    {"kind": "path", "components": ["vlm"], "betas": [0.0, 0.5, 1.0, 1.5], "trials": 10}]


QUICK_DIAGNOSTICS = [{"kind": "energy"}, {"kind": "interference"}]


def demo_plan(quick: bool):
    """The demo: the embedded mt10 bank, baseline + full negation matrix + alpha sweep + alpha* + held-out, the
    removal baselines on the first separation row (E1, each method at its N* of 100-2000 steps) and the relearning
    probe on it, and the diagnostics. The quick demo keeps the first three and the diagnostics that read only the
    weights and the matrix (energy, interference): seconds, and its run directory has what the full demo's has."""
    from tvaudit.audit.plan import parse_plan

    entries = [{"kind": "matrix"}, {"kind": "sweep", "alphas": [0.5, 0.75, 1.0, 1.25, 1.5]}, {"kind": "heldout"},
               {"kind": "unlearn"}, {"kind": "relearn"}, *DEMO_DIAGNOSTICS]
    if quick:
        return parse_plan({"name": "demo-quick", "suite": "mt10", "bank": {"config": "quick"}, "trials": 5,
                           "heldout_trials": 5, "entries": [{"kind": "matrix"},
                                                            {"kind": "sweep", "alphas": [0.5, 1.0, 1.5]},
                                                            {"kind": "heldout"}, *QUICK_DIAGNOSTICS]},
                          "demo --quick")
    return parse_plan({"name": "demo", "suite": "mt10", "bank": {"config": "default"}, "trials": 20,
                       "heldout_trials": 20, "entries": entries}, "demo")


def dim_log(console: Console) -> Callable[[str], None]:
    """A log callback that prints each message as one dim line (markup in the message is not interpreted)."""
    return lambda message: console.print(f"[dim]{escape(message)}[/]", highlight=False)


class _ConsoleLog(logging.Handler):
    """What tvaudit.training logs (each checkpoint run as it trains), as dim lines on the console."""

    def __init__(self, console: Console):
        super().__init__()
        self.log = dim_log(console)

    def emit(self, record: logging.LogRecord) -> None:
        self.log(record.getMessage())


def _clips(run_dir: Path, summary, err: Console) -> None:
    """Render the report's clips (audit.clips) and rewrite the report with them."""
    from tvaudit.audit.clips import render_clips
    from tvaudit.audit.runner import report_run

    replays = render_clips(run_dir, summary, log=dim_log(err))
    report_run(run_dir)
    if not all(r.matches for r in replays):
        err.print("[bold yellow]a replayed clip did not end as its stored episode[/] (its caption says so)",
                  highlight=False)


def _run(plan, run_dir: Path, executor: str | None, workers: int | None, address: str | None, threads: int,
         as_json: bool, extend: bool = False, clips: bool = False) -> None:
    from tvaudit.audit.runner import check_executor
    from tvaudit.cli.diagnose_cmd import DiagnoseBar
    from tvaudit.cli.progress import RoundProgress
    from tvaudit.cli.terminal import print_summary
    from tvaudit.pipeline import default_executor, run_audit
    from tvaudit.rollout.store import ResultsStore
    from tvaudit.rundir import STORE

    err, out = Console(stderr=True, soft_wrap=True), Console()
    t0 = time.perf_counter()
    executor = executor or default_executor(plan)
    check_executor(executor, workers)
    err.print(f"[bold]audit[/] {escape(plan.name)} -> {escape(str(run_dir))} ({executor} executor)", highlight=False)
    err.print("preparing: the bank (built on first use), the policy, the plan's checks", highlight=False)
    progress, diagnosing = RoundProgress(err), DiagnoseBar(err)
    trained = _ConsoleLog(err)  # what the removal / relearning kinds train, as they train it
    logging.getLogger("tvaudit.training").addHandler(trained)
    logging.getLogger("tvaudit.training").setLevel(logging.INFO)
    try:
        summary = run_audit(plan, run_dir, executor, workers, address, threads, extend, on_progress=progress,
                            on_diagnose=diagnosing, log=dim_log(err))
    except KeyboardInterrupt:
        progress.close()
        diagnosing.close()
        if diagnosing.started:
            err.print(f"\n[yellow]interrupted[/] in the diagnostics (finished probes are stored); continue "
                      f"with `tvaudit diagnose {run_dir}`", highlight=False)
            sys.exit(130)
        n = 0
        if (run_dir / STORE).exists():
            with ResultsStore(run_dir / STORE) as store:
                n = store.count()
        err.print(f"\n[yellow]interrupted[/]: {n} episodes are stored in {run_dir / STORE}; "
                  f"continue with `tvaudit resume {run_dir}`", highlight=False)
        sys.exit(130)
    finally:
        progress.close()
        diagnosing.close()
        logging.getLogger("tvaudit.training").removeHandler(trained)
    if clips:
        _clips(run_dir, summary, err)
    if as_json:
        typer.echo(json.dumps(summary.to_json(), indent=2))
    else:
        print_summary(summary, out)
        if summary.errors:
            out.print(f"[yellow]{len(summary.errors)} episodes errored twice[/] (env/physics exceptions, non-finite "
                      "actions; excluded from trials, listed under `errors` in summary.json)", highlight=False)
    (err if as_json else out).print(f"done in {time.perf_counter() - t0:.0f} s; full matrix and figures: "
                                    f"{run_dir / 'index.html'} (and report.md)", highlight=False)


def demo(
    run_dir: Annotated[Path | None, typer.Option(
        "--run-dir", help="Run directory. Default: $TVAUDIT_CACHE/runs/demo (or demo-quick), where TVAUDIT_CACHE "
                          "defaults to ~/.cache/tvaudit.")] = None,
    quick: Annotated[bool, typer.Option(
        "--quick", help="The quick bank (four mt10 skills that learn, built in minutes), 5 trials per cell: a "
                        "first report with separating and collapsing rows.")] = False,
    executor: Annotated[str | None, typer.Option(
        "--executor", help="Where episodes run: local, process or ray. Default: process, one worker per CPU "
                           "(local with --quick: its audit is too short to repay starting workers).")] = None,
    workers: WorkersOpt = None,
    threads: ThreadsOpt = 1,
    as_json: JsonOpt = False,
    clips: ClipsOpt = False,
) -> None:
    """From nothing: build (or reuse) the embedded mt10 bank, audit it, write the report. Rerunning resumes.

    The audit: the no-edit baseline, the negation matrix, the alpha sweep, alpha* and its held-out validation,
    the removal baselines (E1) and the relearning probe on the first separation row (trained checkpoints are
    cached), and the forward-only diagnostics.
    """
    from tvaudit.paths import cache_dir

    run_dir = run_dir or cache_dir() / "runs" / ("demo-quick" if quick else "demo")
    # the quick audit is too short to repay starting worker processes (each loads torch, the simulator, the policy)
    _run(demo_plan(quick), run_dir, executor or ("local" if quick else None), workers, None, threads, as_json,
         clips=clips)


def audit(
    plan_file: Annotated[Path, typer.Argument(help="Audit plan (YAML).")],
    run_dir: Annotated[Path | None, typer.Option(
        "--run-dir", help="Run directory (store, tables, report). Default: $TVAUDIT_CACHE/runs/<plan name>, where "
                          "TVAUDIT_CACHE defaults to ~/.cache/tvaudit.")] = None,
    executor: ExecutorOpt = None,
    workers: WorkersOpt = None,
    address: AddressOpt = None,
    threads: ThreadsOpt = 1,
    as_json: JsonOpt = False,
    extend: Annotated[bool, typer.Option(
        "--extend", help="The run directory holds an earlier version of this plan (e.g. fewer trials): make this "
                         "plan the run's, keeping every stored episode; only the missing ones are rolled out.")]
    = False,
) -> None:
    """Run an audit plan; a run directory that already holds this plan is resumed."""
    from tvaudit.audit.plan import load_plan
    from tvaudit.paths import cache_dir

    plan = load_plan(plan_file)
    _run(plan, run_dir or cache_dir() / "runs" / plan.name, executor, workers, address, threads, as_json, extend)


def resume(
    run_dir: Annotated[Path, typer.Argument(help="A run directory made by `tvaudit audit` or `tvaudit demo`.")],
    executor: ExecutorOpt = None,
    workers: WorkersOpt = None,
    address: AddressOpt = None,
    threads: ThreadsOpt = 1,
    as_json: JsonOpt = False,
) -> None:
    """Finish an interrupted run: roll out only the episodes its store lacks, then rewrite the outputs."""
    from tvaudit.audit.runner import stored_plan

    _run(stored_plan(run_dir), run_dir, executor, workers, address, threads, as_json)


def report(run_dir: Annotated[Path, typer.Argument(help="A run directory with cells.csv and summary.json, or a "
                                                         "study directory (study.json).")],
           clips: ClipsOpt = False) -> None:
    """Rewrite report.md, figures and index.html of a run or a study directory (no rollouts).

    A study directory's pairs are rewritten too; --clips replays a few episodes of a run.
    """
    from tvaudit.audit.runner import report_run
    from tvaudit.audit.study import STUDY_JSON, report_study
    from tvaudit.report import load_summary

    if (run_dir / STUDY_JSON).exists():
        Console().print(f"report: {report_study(run_dir)}", highlight=False)
        return
    index = report_run(run_dir)  # checks the run directory against its store first
    if clips:
        _clips(run_dir, load_summary(run_dir)[0], Console(stderr=True))
    Console().print(f"report: {index}", highlight=False)


def register(app: typer.Typer) -> None:
    """Add this area's commands to the main app."""
    for name, fn in (("demo", demo), ("audit", audit), ("resume", resume), ("report", report)):
        app.command(name, rich_help_panel=AUDIT)(fn)
