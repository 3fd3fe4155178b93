"""`tvaudit vector`, `tvaudit edit`, `tvaudit geometry`, `tvaudit reversibility`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.table import Table

from tvaudit.cli.help import EDITS
from tvaudit.files import check_output, write_json

_console = Console()

Out = Annotated[Path, typer.Option("-o", "--out", help="Output .safetensors (a .manifest.json is written next to it).")]
Force = Annotated[bool, typer.Option("--force", help="Overwrite an existing output.")]
Strict = Annotated[bool, typer.Option("--strict", help="Refuse (exit 2, nothing written) instead of warning when the "
                                      "result is degenerate: a zero task vector, an edit that changes no weight.")]


def vector_cmd(
    expert: Annotated[Path, typer.Argument(help="Expert checkpoint, PEFT adapter dir or MergeVLA expert dir.")],
    base: Annotated[Path, typer.Argument(help="theta_base: the experts' shared initialization.")],
    out: Out,
    force: Force = False,
    strict: Strict = False,
) -> None:
    """Write the task vector tau = EXPERT - BASE (float32)."""
    from tvaudit.vectors.taskvector import write_task_vector

    path = write_task_vector(expert, base, out, force=force, strict=strict)
    _console.print(f"wrote {path}", highlight=False)


edit_app = typer.Typer(
    help="Edit a checkpoint with task vectors: `edit apply EDIT.yaml -o OUT` runs any operator, `edit negate` is "
         "the short form of negation.",
    no_args_is_help=True,
)


@edit_app.command("apply")
def edit_spec_cmd(
    spec: Annotated[Path, typer.Argument(help="Edit spec YAML (any operator: negate, sequential_negate, add, "
                                              "compose, ties, dare, project, random).")],
    out: Out,
    force: Force = False,
    strict: Strict = False,
) -> None:
    """Run the edit an edit spec describes, written as a new checkpoint."""
    from tvaudit.vectors import edit_to_file, load_spec
    from tvaudit.vectors.writer import check_writable

    check_writable(out, force, inputs=[spec])  # the spec file is an input too (the writer knows its checkpoints)
    path = edit_to_file(load_spec(spec), out, force=force, strict=strict)
    _console.print(f"wrote {path}", highlight=False)


@edit_app.command("negate")
def negate_cmd(
    goal: Annotated[Path, typer.Option("--goal", help="theta_goal: the checkpoint to edit.")],
    vector: Annotated[list[Path], typer.Option("--vector", help="A task vector tau_i; repeat for multi-skill negation.")],
    out: Out,
    alpha: Annotated[Optional[float], typer.Option("--alpha", help="Edit strength (> 0).")] = None,
    alpha_single: Annotated[
        float, typer.Option("--alpha-single", help="Without --alpha: alpha = alpha_single / sqrt(#vectors).")
    ] = 1.0,
    components: Annotated[Optional[str], typer.Option("--components", help="Restrict to components, e.g. vlm,action_head.")] = None,
    layers: Annotated[Optional[str], typer.Option("--layers", help="Restrict to a depth band, e.g. 0-7.")] = None,
    rel_norm: Annotated[Optional[float], typer.Option("--rel-norm", help="Rescale the edit to this multiple of ||tau_1||.")] = None,
    dtype: Annotated[Optional[str], typer.Option("--dtype", help="Output dtype (default: the goal's, per tensor).")] = None,
    force: Force = False,
    strict: Strict = False,
) -> None:
    """theta_goal - alpha * sum_i tau_i, written as a new checkpoint."""
    from tvaudit.vectors import edit_to_file, parse_spec

    fields = {"op": "negate", "goal": goal, "vectors": vector, "alpha": alpha, "alpha_single": alpha_single,
              "components": components, "layers": layers, "rel_norm": rel_norm, "dtype": dtype}
    spec = parse_spec({k: v for k, v in fields.items() if v is not None}, where="tvaudit edit negate")
    path = edit_to_file(spec, out, force=force, strict=strict)
    _console.print(f"wrote {path} (alpha={spec.effective_alpha:g})", highlight=False)


def geometry_cmd(
    vectors: Annotated[list[Path], typer.Argument(help="Task vectors tau_1 ... tau_N.")],
    json_out: Annotated[Optional[Path], typer.Option("--json", help="Write the geometry as JSON.")] = None,
    png: Annotated[Optional[Path], typer.Option("--png", help="Write a cosine heatmap.")] = None,
    per_component: Annotated[bool, typer.Option("--per-component", help="Also per component.")] = False,
    force: Force = False,
) -> None:
    """Norms, per-component energy shares and the N x N cosine matrix, in one pass over the vectors."""
    from tvaudit.vectors import cosine_matrix
    from tvaudit.weights import open_checkpoint

    _check_outputs([json_out, png], force, vectors)
    geo = cosine_matrix([open_checkpoint(v) for v in vectors], per_component=per_component)
    table = Table(title="cosine (all weights)", title_justify="left")
    table.add_column("vector")
    table.add_column("||tau||", justify="right")
    for name in geo.names:
        table.add_column(name, justify="right")
    for name, norm, row in zip(geo.names, geo.norms, geo.cosine):
        table.add_row(name, f"{norm:.4g}", *("-" if c is None else f"{c:.3f}" for c in row))
    _console.print(table)
    if geo.off_diagonal_mean() is not None:
        _console.print(f"off-diagonal mean cosine: {geo.off_diagonal_mean():.4f}", highlight=False)
    for comp, v in (geo.per_component or {}).items():
        shares = ", ".join("-" if s is None else f"{s:.3f}" for s in v["energy_share"])
        _console.print(f"{comp}: energy share {shares}", highlight=False)
    if json_out is not None:
        geo.write_json(json_out)
        _console.print(f"wrote {json_out}", highlight=False)
    if png is not None:
        geo.plot(png)
        _console.print(f"wrote {png}", highlight=False)


def reversibility_cmd(
    theta: Annotated[Path, typer.Option("--theta", help="The checkpoint to edit and restore (theta_goal).")],
    vector: Annotated[Path, typer.Option("--vector", help="The task vector tau.")],
    alpha: Annotated[float, typer.Option("--alpha", help="Edit strength (> 0).")] = 1.0,
    dtypes: Annotated[str, typer.Option("--dtypes", help="Precisions to test.")] = "float32,bfloat16",
    json_out: Annotated[Optional[Path], typer.Option("--json", help="Write the figures as JSON.")] = None,
    force: Force = False,
) -> None:
    """((theta - alpha tau) + alpha tau) vs theta: max abs difference and fraction of changed weights."""
    from tvaudit.vectors import reversibility
    from tvaudit.weights import open_checkpoint

    _check_outputs([json_out], force, [theta, vector])
    res = reversibility(open_checkpoint(theta), open_checkpoint(vector), alpha,
                        tuple(d.strip() for d in dtypes.split(",") if d.strip()))
    table = Table(title=f"round trip (alpha={alpha:g})", title_justify="left")
    for col in ("dtype", "max |diff|", "changed", "of weights", "fraction"):
        table.add_column(col, justify="right")
    for d, r in res.items():
        table.add_row(d, f"{r['max_abs_diff']:.3g}", str(r["n_changed"]), str(r["n_weights"]), f"{r['frac_changed']:.3g}")
    _console.print(table)
    if json_out is not None:
        write_json(json_out, res, indent=2)
        _console.print(f"wrote {json_out}", highlight=False)


def _check_outputs(outputs: list[Path | None], force: bool, inputs: list[Path]) -> None:
    """Every output named, refused before any is written: an input (a checkpoint dir's files too), or existing
    without --force."""
    files = [f for p in inputs for f in ([*p.rglob("*")] if p.is_dir() else [p])]
    for out in outputs:
        if out is not None:
            check_output(out, force=force, inputs=files)


def register(app: typer.Typer) -> None:
    """Add this area's commands to the main app."""
    app.command("vector", rich_help_panel=EDITS)(vector_cmd)
    app.add_typer(edit_app, name="edit", rich_help_panel=EDITS)
    app.command("geometry", rich_help_panel=EDITS)(geometry_cmd)
    app.command("reversibility", rich_help_panel=EDITS)(reversibility_cmd)
