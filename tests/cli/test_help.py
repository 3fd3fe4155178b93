"""`tvaudit --help` and every command's help read at 80 columns: no type placeholders, -h, --version,
commands grouped by workflow, defaults shown; a command another area adds lands in a panel unedited."""

import os
import re
import subprocess
import sys

import pytest
import typer

from tvaudit import __version__
from tvaudit.cli import command
from tvaudit.cli.help import AUDIT, OTHER, tidy

TVAUDIT = [sys.executable, "-c", "from tvaudit.cli import main; main()"]
PLACEHOLDER = re.compile(r"<(bool|int|float|str|path|Path|list\[[^\]]*\])>|\{[a-z_]+\}")


def run(*args, columns=80):
    env = {**os.environ, "COLUMNS": str(columns), "TERM": "dumb"}
    return subprocess.run([*TVAUDIT, *args], capture_output=True, text=True, env=env, timeout=120)


def every_command_path(cmd, prefix=()):
    yield prefix
    for name, sub in (getattr(cmd, "commands", None) or {}).items():
        yield from every_command_path(sub, (*prefix, name))


def test_top_level_help_groups_commands_by_workflow():
    out = run("-h").stdout
    panels = re.findall(r"╭─ (.+?) ─", out)
    assert panels[:2] == ["Options", AUDIT]
    audit_panel = out.split(f"╭─ {AUDIT} ─")[1].split("╰")[0]
    assert re.findall(r"│ (\w+) ", audit_panel)[:5] == ["demo", "audit", "resume", "report", "replay"]
    assert "--version" in out and "--install-completion" not in out


@pytest.mark.slow
def test_no_help_page_has_type_placeholders_or_overflows():
    for path in every_command_path(command()):
        proc = run(*path, "--help")
        assert proc.returncode == 0, (path, proc.stderr)
        assert not PLACEHOLDER.search(proc.stdout), (path, PLACEHOLDER.search(proc.stdout).group(0))
        assert max(map(len, proc.stdout.splitlines())) <= 80, path


def test_short_help_version_and_usage_names():
    audit = run("audit", "-h").stdout
    assert "Usage: tvaudit audit [OPTIONS] PLAN_FILE" in audit
    assert "--run-dir" in audit and "RUN_DIR" in audit and "$TVAUDIT_CACHE/runs/<plan name>" in audit
    demo = run("demo", "-h").stdout
    assert "$TVAUDIT_CACHE/runs/demo" in demo and "~/.cache/tvaudit" in demo
    assert run("--version").stdout.strip() == f"tvaudit {__version__}"


def test_help_loads_no_heavy_library():
    # every command would otherwise wait seconds for torch, scipy, statsmodels and matplotlib before it starts
    code = ("import sys\nfrom tvaudit.cli import main\n"
            "for args in (['-h'], ['--version'], ['audit', '-h'], ['study', '-h'], ['summarize', '-h'], ['serve', '-h']):\n"
            "    sys.argv = ['tvaudit', *args]\n"
            "    try:\n        main()\n    except SystemExit:\n        pass\n"
            "print(sorted(m for m in ('torch', 'scipy', 'statsmodels', 'matplotlib') if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[-1] == "[]"


def test_edit_is_a_group():
    out = run("edit", "-h").stdout
    assert "apply" in out and "negate" in out and "--spec" not in out


def test_a_new_area_needs_no_edit_here():
    app = typer.Typer()
    app.command("audit", rich_help_panel=AUDIT)(lambda: None)
    app.command("diagnose", rich_help_panel="Diagnostics")(lambda: None)
    app.command("study")(lambda: None)
    group = tidy(typer.main.get_command(app))
    assert list(group.commands) == ["audit", "diagnose", "study"]  # known panels first, then the area's, then OTHER
    assert group.commands["study"].rich_help_panel == OTHER


def test_a_full_disk_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys):
    """Any command that meets an OSError (here ENOSPC as `summarize` publishes its JSON) says so in one line,
    naming the file, instead of a traceback."""
    import errno
    import shutil
    from pathlib import Path

    from tvaudit.cli import main

    cells = tmp_path / "cells.csv"
    shutil.copy(Path(__file__).parents[1] / "stats" / "data" / "phase1_cells.csv", cells)
    out = tmp_path / "s.json"

    def full(src, dst):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(dst))

    monkeypatch.setattr(os, "replace", full)
    monkeypatch.setattr(sys, "argv", ["tvaudit", "summarize", str(cells), "--json", str(out), "--n-bootstrap", "10"])
    with pytest.raises(SystemExit) as e:
        main()
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and err == [f"error: {out}: No space left on device"]
    assert not out.exists()
