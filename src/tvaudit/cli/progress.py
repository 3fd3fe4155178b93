"""Progress of an audit, per round: a bar on a terminal, plain lines when the output is piped.

A run plans rounds until nothing is missing (later entries wait for earlier results), so the
number of rounds is not known in advance; each round names the entries it rolls out and how many
episodes it runs, and the count of episodes run so far is kept across rounds. Success rates are
not shown while running: they would pool the baseline with every edit.
"""

from __future__ import annotations

import time

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

PLAIN_EVERY_S = 60.0  # piped output: a line per round, and one a minute within a long round


class RoundProgress:
    """on_progress(phase, engine progress) of `tvaudit.audit.runner.Audit`, drawn on `console`."""

    def __init__(self, console: Console):
        self.console = console
        self.tty = console.is_terminal
        self.bar: Progress | None = None
        self.task = None
        self.phase: str | None = None
        self.round = 0
        self.before = 0  # episodes run in earlier rounds of this invocation
        self.done = 0
        self.started = self.last_line = 0.0

    def __call__(self, phase: str, p) -> None:
        if phase != self.phase:
            self._start(phase, p)
        todo = p.total - p.skipped
        self.done = p.done
        if self.bar is not None:
            self.bar.update(self.task, completed=p.done if todo else 1, errors=p.errors)
        elif time.perf_counter() - self.last_line >= PLAIN_EVERY_S and p.done < todo:
            self._line(f"  {p.done}/{todo} episodes, {p.errors} errored, {self._elapsed()}")
        if p.done == todo:
            self._end(p)

    def _start(self, phase: str, p) -> None:
        self._close_bar()
        self.before += self.done
        self.done = 0
        self.round += 1
        self.phase = phase
        self.started = time.perf_counter()
        todo = p.total - p.skipped
        stored = f" ({p.skipped} already stored)" if p.skipped else ""
        self._line(f"round {self.round}: {phase}: {todo} episodes{stored}")
        if self.tty and todo:
            self.bar = Progress(TextColumn(f"round {self.round}"), BarColumn(bar_width=24), MofNCompleteColumn(),
                                TextColumn("errors {task.fields[errors]}"), TimeElapsedColumn(), TextColumn("ETA"),
                                TimeRemainingColumn(), console=self.console, transient=True)
            self.bar.start()
            self.task = self.bar.add_task("", total=todo, errors=0)

    def _end(self, p) -> None:
        if self.phase is None:
            return
        self._close_bar()
        total = self.before + p.done
        self._line(f"round {self.round} done: {p.done} episodes, {p.errors} errored, {self._elapsed()} "
                   f"({total} episodes run so far)")
        self.phase = None

    def _elapsed(self) -> str:
        return f"{time.perf_counter() - self.started:.0f} s"

    def _line(self, text: str) -> None:
        self.last_line = time.perf_counter()
        self.console.print(text, highlight=False, markup=False)

    def _close_bar(self) -> None:
        if self.bar is not None:
            self.bar.stop()
            self.bar = None

    def close(self) -> None:
        self._close_bar()
