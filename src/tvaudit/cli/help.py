"""Help pages that read at 80 columns: commands grouped by workflow, values named instead of typed.

typer prints a type for every parameter (`--quick <bool>`, `{plan_file}`, `<list[Path]>`). `tidy`
rewrites the built click tree once, before it runs: a flag shows nothing, an option's value is
named after the option (`--run-dir RUN_DIR`, as argparse does), an argument is `PLAN_FILE` in the
usage line (`[RUN_DIR]` when optional), and the commands are ordered by their panel in `PANELS`.
An area registers a command under a panel with `rich_help_panel=`; a command without one is
listed under `OTHER`, after them, so a new command needs no edit here.
"""

from __future__ import annotations

import types

AUDIT = "Audit a policy"
STATS = "Statistics from counts tables"
EDITS = "Task vectors and edits"
BANK = "The embedded model bank"
SERVE = "Serving a policy"
OTHER = "More commands"
PANELS = (AUDIT, STATS, EDITS, BANK, SERVE, OTHER)


def _argument_usage(param) -> str:
    name = param.metavar
    name = name if param.required else f"[{name}]"
    return name + ("..." if param.nargs != 1 else "")


def _tidy_param(param) -> None:
    if param.param_type_name == "argument":
        if param.metavar is None:
            param.metavar = param.name.upper()
        usage = _argument_usage(param)
        # typer asks the instance for its usage name and its type column; answer with the name alone
        param._usage_display_name = types.MethodType(lambda self: usage, param)
        param.display_type_rich = types.MethodType(lambda self, ctx: None, param)
    elif param.metavar is None:
        param.metavar = "" if param.is_flag else param.name.upper()


def _tidy_help_option(command) -> None:
    """click builds the -h / --help option when a context asks for it: tidy it then."""
    build = command.get_help_option

    def get_help_option(ctx):
        option = build(ctx)
        if option is not None:
            _tidy_param(option)
        return option

    command.get_help_option = get_help_option


def tidy(command, panel: str | None = None):
    """`command` (a click command or group built by typer) with tidy help, recursively; returns it."""
    for param in command.params:
        _tidy_param(param)
    _tidy_help_option(command)
    subcommands = getattr(command, "commands", None)
    if subcommands:
        for sub in subcommands.values():
            if panel is None and not isinstance(getattr(sub, "rich_help_panel", None), str):  # typer: a placeholder
                sub.rich_help_panel = OTHER
            tidy(sub, panel="")
        if panel is None:  # the top level: panels in workflow order, commands in registration order within one
            order = sorted(subcommands, key=lambda n: _panel_rank(subcommands[n].rich_help_panel))
            command.commands = {n: subcommands[n] for n in order}
    return command


def _panel_rank(panel: str) -> float:
    """An area's own panel goes after the known ones, before OTHER."""
    return PANELS.index(panel) if panel in PANELS else PANELS.index(OTHER) - 0.5
