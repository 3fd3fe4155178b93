"""`tvaudit diagnose RUN_DIR`: the diagnostics of an audited run (no rollouts)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
)

from tvaudit.cli.help import AUDIT


class DiagnoseBar:
    """A rich progress bar per probe: steps done / to do; drawn from the first probe's first step on."""

    def __init__(self, console: Console):
        self.progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TimeElapsedColumn(), console=console)
        self.tasks: dict[str, int] = {}
        self.started = False

    def __call__(self, probe: str, done: int, total: int) -> None:
        if not self.started:
            self.progress.start()
            self.started = True
        if probe not in self.tasks:
            self.tasks[probe] = self.progress.add_task(f"diagnostics: {probe}", total=max(total, 1))
        self.progress.update(self.tasks[probe], completed=done)

    def close(self) -> None:
        if self.started:
            self.progress.stop()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def run_diagnostics(run_dir: Path, console: Console, defaults: bool, force: bool = False) -> dict:
    from tvaudit.diagnostics import Diagnose

    with DiagnoseBar(console) as bar:
        return Diagnose(run_dir, defaults=defaults, force=force, on_progress=bar).run()


def diagnose(
    run_dir: Annotated[Path, typer.Argument(help="A run directory made by `tvaudit audit` or `tvaudit demo`.")],
    force: Annotated[bool, typer.Option("--force", help="Recompute every probe, even those already stored.")] = False,
) -> None:
    """Forward-only diagnostics of a run (no rollouts): alignment, CKA, sharpness, interference, ...

    The plan's diagnostic entries, or every probe with its defaults, into diagnostics.json and the report:
    alignment score and its calibration, CKA, sharpness, interference graph, action agreement, energy, the
    loss along the plan's edit paths. Resumable.
    """
    from tvaudit.audit.runner import report_run

    console = Console()
    doc = run_diagnostics(run_dir, console, defaults=True, force=force)
    stored = [p for p, how in doc["run"]["probes"].items() if how == "stored"]
    note = f" ({', '.join(stored)} read back from the store)" if stored else ""
    console.print(f"diagnostics: {run_dir / 'diagnostics.json'}{note}; report: {report_run(run_dir)}", highlight=False,
                  soft_wrap=True)


def register(app: typer.Typer) -> None:
    app.command("diagnose", rich_help_panel=AUDIT)(diagnose)
