"""The `tvaudit` command line: one typer app, each area registers its commands."""

from __future__ import annotations

import sys
import warnings
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape

from tvaudit import __version__, isa
from tvaudit.cli import audit_cmd, bank_cmd, diagnose_cmd, runs_cmd, serve_cmd, stats_cmd, study_cmd, weights_cmd
from tvaudit.cli.help import tidy
from tvaudit.errors import TvauditError, TvauditWarning

app = typer.Typer(
    name="tvaudit",
    help="Edit robot policies with task vectors and audit every edit in closed loop. Start with `tvaudit demo "
         "--quick` (a first report in minutes), then `tvaudit demo` (the full mt10 audit).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)
for _area in (audit_cmd, runs_cmd, study_cmd, diagnose_cmd, stats_cmd, weights_cmd, bank_cmd, serve_cmd):
    _area.register(app)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"tvaudit {__version__}")
        raise typer.Exit()


@app.callback()
def _root(version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                                help="Print the version and exit.")] = False) -> None:
    pass


_stderr = Console(stderr=True, soft_wrap=True)  # soft wrap: a message stays one line, whatever the terminal


_default_show = warnings.showwarning


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    if issubclass(category, TvauditWarning):
        _stderr.print(f"[bold yellow]warning:[/] {escape(str(message))}", highlight=False)
    else:
        _default_show(message, category, filename, lineno, file, line)


def command():
    """The click command tree of `tvaudit`, with tidy help (cli.help)."""
    return tidy(typer.main.get_command(app))


def main() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("always", TvauditWarning)
        warnings.showwarning = _show_warning
        try:
            isa.level()  # a bad TVAUDIT_ISA is one line before any command runs
            command()(prog_name="tvaudit")
        except TvauditError as e:
            _stderr.print(f"[bold red]error:[/] {escape(str(e))}", highlight=False)
            sys.exit(2)
        except OSError as e:  # the machine, not tvaudit: a full disk, a permission, a vanished file
            where = " -> ".join(str(f) for f in (e.filename, e.filename2) if f is not None)
            _stderr.print(f"[bold red]error:[/] {escape(where or 'a file')}: {escape(e.strerror or str(e))}",
                          highlight=False)
            sys.exit(2)
