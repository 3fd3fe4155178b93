"""`tvaudit replay | export`: a finished run directory, read back (nothing is added to its store)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console

from tvaudit.cli.help import AUDIT
from tvaudit.errors import TvauditError
from tvaudit.files import check_output


def store_files(run_dir: Path) -> list[Path]:
    """A run's store and its SQLite companions: never an output."""
    from tvaudit.rollout.store import sqlite_files
    from tvaudit.rundir import STORE

    return sqlite_files(run_dir / STORE)


RunDirArg = Annotated[Path, typer.Argument(help="A run directory made by `tvaudit audit` or `tvaudit demo`.")]


def replay(
    run_dir: RunDirArg,
    condition: Annotated[str, typer.Option("--condition", help="Condition label (e.g. baseline, neg_reach, "
                                                               "neg_reach@a0.5) or condition id.")],
    skill: Annotated[str, typer.Option("--skill", help="The evaluated skill.")],
    init: Annotated[int, typer.Option("--init", help="Init index of the stored episode.")],
    out: Annotated[Optional[Path], typer.Option("-o", "--out", help="Write the rendered episode here (MP4); "
                                                                    "without it, only the outcome is checked.")]
    = None,
    seed: Annotated[Optional[int], typer.Option("--seed", help="Episode seed (default: the plan's first).")] = None,
    size: Annotated[int, typer.Option("--size", help="Frame side in pixels (a multiple of 16).")] = 320,
    camera: Annotated[Optional[str], typer.Option(
        "--camera", help="Camera (default: Meta-World corner, LIBERO agentview).")] = None,
    fps: Annotated[int, typer.Option("--fps", help="Frames per second of the video.")] = 40,
    every: Annotated[int, typer.Option("--every", help="Render every n-th step.")] = 1,
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing output.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the outcomes as JSON.")] = False,
) -> None:
    """Re-run one stored episode deterministically and render it offscreen; exit 1 if it ends otherwise."""
    from tvaudit.audit.replay import ReplayRun, describe

    if out is not None:
        check_output(out, force=force, inputs=store_files(run_dir))
        if out.suffix.lower() != ".mp4":
            raise TvauditError(f"-o {out}: the video is an MP4; name it *.mp4")
    err = Console(stderr=True)
    with ReplayRun.open(run_dir) as run:
        r = run.replay(condition, skill, init, seed, out, size, camera, fps, every)
    if as_json:
        typer.echo(json.dumps(r.to_json(), indent=2))
    else:
        console = Console()
        console.print(f"stored:   {describe(r.stored)}\nreplayed: {describe(r.outcome)}", highlight=False)
        if out is not None:
            console.print(f"wrote {out} ({r.frames} frames)", highlight=False)
    if not r.matches:
        err.print("[bold yellow]the replay did not end as the stored episode[/] (see tvaudit.audit.replay on batch "
                  "numerics)", highlight=False)
        sys.exit(1)


def export(
    run_dir: RunDirArg,
    out: Annotated[Optional[Path], typer.Option(
        "-o", "--out", help="Output file. Default: RUN_DIR/episodes.jsonl (or .parquet).")] = None,
    fmt: Annotated[str, typer.Option("--format", help="jsonl (JSON lines) or parquet (needs pyarrow).")] = "jsonl",
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing output.")] = False,
) -> None:
    """Write one record per stored episode (condition, skill, init index, seed, outcome, error) for analysis."""
    from tvaudit.audit.export import FORMATS, export_episodes

    if fmt not in FORMATS:
        raise TvauditError(f"--format {fmt!r}: choose {' or '.join(FORMATS)}")
    out = out or run_dir / f"episodes.{fmt}"
    check_output(out, force=force, inputs=store_files(run_dir))
    n = export_episodes(run_dir, out, fmt)
    Console().print(f"wrote {n} episode records to {out}", highlight=False)


def register(app: typer.Typer) -> None:
    """Add this area's commands to the main app."""
    app.command("replay", rich_help_panel=AUDIT)(replay)
    app.command("export", rich_help_panel=AUDIT)(export)
