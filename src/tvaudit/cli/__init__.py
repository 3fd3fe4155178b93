"""The `tvaudit` command line: one typer app, each area registers its commands."""

from __future__ import annotations

import sys

import typer
from rich.console import Console

from tvaudit.cli import audit_cmd, bank_cmd, serve_cmd, stats_cmd, weights_cmd
from tvaudit.errors import TvauditError

app = typer.Typer(
    name="tvaudit",
    help="Edit robot policies with task vectors and audit every edit in closed loop.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
for _area in (weights_cmd, bank_cmd, audit_cmd, stats_cmd, serve_cmd):
    _area.register(app)


def main() -> None:
    try:
        app()
    except TvauditError as e:
        Console(stderr=True).print(f"[bold red]error:[/] {e}", highlight=False)
        sys.exit(2)
