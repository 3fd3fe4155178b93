"""One output rule for every command that writes a file: an output is never one of its inputs (the same file, a
symlink or a hard link to it, a run's store), and an existing file needs --force. Each refusal is one line, exit 2,
with every input's bytes unchanged."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
import yaml
from safetensors.torch import load_file, save_file
from typer.testing import CliRunner

from tvaudit.cli import app
from tvaudit.errors import TvauditError

PHASE1 = Path(__file__).parents[1] / "stats" / "data" / "phase1_cells.csv"


def _run_dir(tmp_path: Path) -> Path:
    run = tmp_path / "run"
    run.mkdir()
    (run / "store.sqlite").write_bytes(b"a store the outputs must never replace")
    return run


OUT = object()  # where a command's output goes in its argv


def commands(ckpt, tmp_path: Path) -> dict[str, tuple[list, Path]]:
    """Each writing command: (argv with OUT where its output is named, one of its inputs)."""
    spec = tmp_path / "spec.yaml"
    spec.write_text(yaml.safe_dump({"op": "negate", "goal": str(ckpt["goal"]), "vectors": [str(ckpt["tau0"])]}))
    cells = tmp_path / "cells.csv"
    shutil.copy(PHASE1, cells)
    run = _run_dir(tmp_path)
    expert = tmp_path / "expert.safetensors"
    save_file({k: v + 1 if v.is_floating_point() else v for k, v in load_file(ckpt["base"]).items()}, str(expert))
    return {
        "vector": (["vector", expert, ckpt["base"], "-o", OUT], ckpt["base"]),
        "edit negate": (["edit", "negate", "--goal", ckpt["goal"], "--vector", ckpt["tau0"], "-o", OUT], ckpt["tau0"]),
        "edit apply": (["edit", "apply", spec, "-o", OUT], spec),
        "geometry --json": (["geometry", ckpt["tau0"], ckpt["tau1"], "--json", OUT], ckpt["tau1"]),
        "geometry --png": (["geometry", ckpt["tau0"], ckpt["tau1"], "--png", OUT], ckpt["tau0"]),
        "reversibility --json": (["reversibility", "--theta", ckpt["goal"], "--vector", ckpt["tau0"], "--json", OUT],
                                 ckpt["goal"]),
        "summarize --json": (["summarize", cells, "--json", OUT], cells),
        "summarize --markdown": (["summarize", cells, "--markdown", OUT], cells),
        "export": (["export", run, "-o", OUT, "--format", "jsonl"], run / "store.sqlite"),
        "replay": (["replay", run, "--condition", "baseline", "--skill", "s0", "--init", "0", "-o", OUT],
                   run / "store.sqlite"),
    }


def _refused(argv: list, out) -> str:
    res = CliRunner().invoke(app, [str(out if a is OUT else a) for a in argv])
    assert isinstance(res.exception, TvauditError), (res.output, res.exception)
    return str(res.exception)


@pytest.mark.parametrize("name", ["vector", "edit negate", "edit apply", "geometry --json", "geometry --png",
                                  "reversibility --json", "summarize --json", "summarize --markdown", "export",
                                  "replay"])
@pytest.mark.parametrize("how", ["same path", "hard link", "symlink"])
def test_no_command_writes_onto_one_of_its_inputs(ckpt, tmp_path, name, how):
    argv, source = commands(ckpt, tmp_path)[name]
    before = Path(source).read_bytes()
    out = source
    if how != "same path":  # the output names the input through another path
        out = tmp_path / f"alias{Path(source).suffix}"
        (os.link if how == "hard link" else os.symlink)(source, out)
    message = _refused([*argv, "--force"], out)
    assert "is one of the inputs" in message and "\n" not in message
    assert Path(source).read_bytes() == before


@pytest.mark.parametrize("name", ["geometry --json", "geometry --png", "reversibility --json", "summarize --json",
                                  "export"])
def test_an_existing_output_needs_force(ckpt, tmp_path, name):
    argv, _ = commands(ckpt, tmp_path)[name]
    existing = tmp_path / "existing.out"
    existing.write_bytes(b"keep me")
    assert "already exists; pass --force" in _refused(argv, existing)
    assert existing.read_bytes() == b"keep me"
