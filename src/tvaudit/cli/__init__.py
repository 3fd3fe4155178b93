"""The `tvaudit` command line: one typer app, each area registers its commands."""

from __future__ import annotations

import sys
import warnings

import typer
from rich.console import Console
from rich.markup import escape

from tvaudit.cli import audit_cmd, bank_cmd, diagnose_cmd, serve_cmd, stats_cmd, study_cmd, weights_cmd
from tvaudit.errors import TvauditError, TvauditWarning

app = typer.Typer(
    name="tvaudit",
    help="Edit robot policies with task vectors and audit every edit in closed loop.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
for _area in (weights_cmd, bank_cmd, audit_cmd, study_cmd, diagnose_cmd, stats_cmd, serve_cmd):
    _area.register(app)

_stderr = Console(stderr=True, soft_wrap=True)  # soft wrap: a message stays one line, whatever the terminal


_default_show = warnings.showwarning


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    if issubclass(category, TvauditWarning):
        _stderr.print(f"[bold yellow]warning:[/] {escape(str(message))}", highlight=False)
    else:
        _default_show(message, category, filename, lineno, file, line)


def main() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("always", TvauditWarning)
        warnings.showwarning = _show_warning
        try:
            app()
        except TvauditError as e:
            _stderr.print(f"[bold red]error:[/] {escape(str(e))}", highlight=False)
            sys.exit(2)
