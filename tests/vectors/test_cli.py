"""The CLI forms: vector, edit negate, edit --spec, geometry, reversibility."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from tvaudit.cli import app
from tvaudit.errors import TvauditError
from tvaudit.weights.layouts import open_checkpoint
from tvaudit.weights.synthetic import write_mergevla_base, write_mergevla_expert

runner = CliRunner()


def ok(args):
    res = runner.invoke(app, [str(a) for a in args])
    assert res.exit_code == 0, (res.output, res.exception)
    return res


@pytest.fixture
def mergevla(tmp_path):
    base = write_mergevla_base(tmp_path / "base", seed=0)
    goal = write_mergevla_base(tmp_path / "goal", seed=5)
    experts = [write_mergevla_expert(tmp_path / f"exp{i}", base, seed=10 + i) for i in range(2)]
    return {"base": base, "goal": goal, "experts": experts}


def test_vector_then_negate_on_mergevla_dirs(mergevla, tmp_path):
    taus = []
    for i, e in enumerate(mergevla["experts"]):
        out = tmp_path / f"tau{i}.safetensors"
        ok(["vector", e, mergevla["base"], "-o", out])
        taus.append(out)
        assert (tmp_path / f"tau{i}.manifest.json").is_file()
    tau = load_file(str(taus[0]))
    assert any(k.startswith("action_head.") for k in tau) and any(".layers." in k for k in tau)
    out = tmp_path / "neg.safetensors"
    ok(["edit", "negate", "--goal", mergevla["goal"], "--vector", taus[0], "--vector", taus[1], "--alpha", 0.5,
        "--components", "vlm,action_head", "--layers", "0-1", "-o", out])
    goal = open_checkpoint(mergevla["goal"])
    got = load_file(str(out))
    t1 = load_file(str(taus[1]))
    assert set(got) == set(goal.keys())
    for k in goal.keys():
        g = goal.get(k)
        want = g.float() - 0.5 * (tau.get(k, torch.zeros_like(g, dtype=torch.float32)) + t1.get(k, 0))
        in_band = ".layers." in k or ".mlp_resnet_blocks." in k
        if not in_band:
            want = g.float()
        torch.testing.assert_close(got[k].float(), want.to(g.dtype).float(), msg=k)
    # existing output: refused without --force, accepted with it
    res = runner.invoke(app, ["edit", "negate", "--goal", str(mergevla["goal"]), "--vector", str(taus[0]),
                              "--alpha", "1", "-o", str(out)])
    assert isinstance(res.exception, TvauditError) and "--force" in str(res.exception)
    ok(["edit", "negate", "--goal", mergevla["goal"], "--vector", taus[0], "--alpha", 1, "-o", out, "--force"])


def test_edit_spec_for_every_operator(ckpt, tmp_path):
    specs = {
        "negate": "op: negate\nvectors: [tau0.safetensors, tau1.safetensors]\nalpha_single: 1.0\n",
        "sequential_negate": "op: sequential_negate\nsteps:\n  - {vector: tau0.safetensors, alpha: 1.0}\n"
                             "  - {vector: tau2.safetensors, alpha: 1.0}\n",
        "add": "op: add\nvectors: tau0.safetensors\nrel_norm: 1.0\n",
        "compose": "op: compose\nanchor: base\nbase: base.safetensors\nvectors: [tau0.safetensors, tau1.safetensors]\n"
                   "how: mean\n",
        "ties": "op: ties\nanchor: base\nbase: base.safetensors\nvectors: [tau0.safetensors, tau1.safetensors]\n"
                "density: 0.3\n",
        "dare": "op: dare\nanchor: base\nbase: base.safetensors\nvectors: [tau0.safetensors, tau1.safetensors]\n"
                "drop: 0.9\nseed: 0\n",
        "project": "op: project\nmode: retain_orthogonal\nvectors: [tau0.safetensors, tau2.safetensors]\n"
                   "retain: [tau1.safetensors]\nalpha: 0.5\ncomponents: [vlm]\n",
        "random": "op: random\nvector: tau0.safetensors\nseed: 3\nmatch: per_tensor\n",
    }
    from tvaudit.vectors import operator_names

    assert sorted(specs) == [op for op in operator_names() if op != "replace"]  # in place only: test_replace.py
    for op, text in specs.items():
        p = tmp_path / f"{op}.yaml"
        p.write_text("goal: goal.safetensors\n" + text)
        out = tmp_path / f"{op}.out.safetensors"
        ok(["edit", "apply", p, "-o", out])
        m = json.loads((tmp_path / f"{op}.out.manifest.json").read_text())
        assert m["operator"] == op
        assert len(load_file(str(out))) == len(load_file(str(ckpt["goal"])))


def test_edit_is_a_group_of_apply_and_negate(tmp_path):
    res = runner.invoke(app, ["edit", "apply", str(tmp_path / "missing.yaml")])
    assert res.exit_code == 2 and "Missing option" in res.output and not list(tmp_path.iterdir())
    res = runner.invoke(app, ["edit", "--spec", "x.yaml"])
    assert res.exit_code == 2 and "No such option" in res.output


def test_geometry_and_reversibility_commands(ckpt, tmp_path):
    ok(["geometry", ckpt["tau0"], ckpt["tau1"], ckpt["tau2"], "--json", tmp_path / "g.json", "--png", tmp_path / "g.png",
        "--per-component"])
    g = json.loads((tmp_path / "g.json").read_text())
    assert len(g["cosine"]) == 3 and set(g["per_component"]) >= {"vlm", "action_head"}
    assert (tmp_path / "g.png").stat().st_size > 0
    ok(["reversibility", "--theta", ckpt["goal"], "--vector", ckpt["tau0"], "--alpha", 1.0, "--json", tmp_path / "r.json"])
    r = json.loads((tmp_path / "r.json").read_text())
    assert set(r) == {"float32", "bfloat16"} and r["float32"]["n_weights"] > 0


def test_installed_entry_point_prints_clean_error(ckpt, tmp_path):
    code = "from tvaudit.cli import main; main()"
    res = subprocess.run([sys.executable, "-c", code, "edit", "negate", "--goal", str(ckpt["goal"]), "--vector",
                          str(ckpt["tau0"]), "--alpha", "-1", "-o", str(tmp_path / "o.safetensors")],
                         capture_output=True, text=True)
    assert res.returncode == 2
    assert "alpha must be > 0" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "o.safetensors").exists()
    assert res.stdout == ""


def tvaudit_main(*args, cwd):
    code = "from tvaudit.cli import main; main()"
    return subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True, cwd=cwd,
                          check=False)


@pytest.mark.parametrize("case", ["alpha overflow", "existing dir", "binary spec"])
def test_bad_input_is_a_clear_error_before_anything_is_written(ckpt, tmp_path, case):
    (tmp_path / "outdir").mkdir()
    (tmp_path / "edit.yaml").write_bytes(b"\x93\xff binary")
    negate = ["edit", "negate", "--goal", ckpt["goal"], "--vector", ckpt["tau0"]]
    args, fragment = {
        "alpha overflow": ([*negate, "--alpha", "1e39", "-o", tmp_path / "o.safetensors"], "alpha must be > 0"),
        "existing dir": ([*negate, "--alpha", "1", "-o", tmp_path / "outdir"], "outdir is a directory"),
        "binary spec": (["edit", "apply", tmp_path / "edit.yaml", "-o", tmp_path / "o.safetensors"],
                        "not a text file"),
    }[case]
    before = sorted(tmp_path.rglob("*"))
    res = runner.invoke(app, [str(a) for a in args])
    assert isinstance(res.exception, TvauditError) and fragment in str(res.exception), res.exception
    assert sorted(tmp_path.rglob("*")) == before


def test_long_error_message_is_one_line_with_exit_code_2(ckpt, tmp_path):
    long = tmp_path / ("a_directory_name_long_enough_that_the_message_is_wider_than_a_terminal_" * 2)
    long.mkdir()
    res = tvaudit_main("edit", "negate", "--goal", ckpt["goal"], "--vector", ckpt["tau0"], "--alpha", "1e39",
                       "-o", long / "o.safetensors", cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    assert res.stderr.startswith("error: ") and res.stderr.count("\n") == 1 and "alpha must be > 0" in res.stderr
    assert "Traceback" not in res.stderr and res.stdout == ""
    assert list(long.iterdir()) == []


def test_zero_task_vector_warns_in_one_line_and_strict_refuses(ckpt, tmp_path):
    copy = tmp_path / "copy_of_base.safetensors"
    copy.write_bytes(ckpt["base"].read_bytes())
    res = tvaudit_main("vector", copy, ckpt["base"], "-o", "zero.safetensors", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert res.stderr.startswith("warning: ") and res.stderr.count("\n") == 1 and "is zero" in res.stderr
    assert json.loads((tmp_path / "zero.manifest.json").read_text())["params"]["norm"] == 0.0
    res = runner.invoke(app, ["vector", "--strict", str(copy), str(ckpt["base"]), "-o", "zero_strict.safetensors"])
    assert isinstance(res.exception, TvauditError) and "is zero" in str(res.exception)
    assert not list(tmp_path.glob("zero_strict*"))


def test_edit_strict_refuses_an_edit_that_changes_nothing(ckpt, tmp_path):
    args = ["edit", "negate", "--goal", ckpt["goal"], "--vector", ckpt["tau_part"], "--alpha", "1",
            "--components", "proprio_projector", "-o", tmp_path / "o.safetensors"]
    res = runner.invoke(app, [str(a) for a in [*args, "--strict"]])
    assert isinstance(res.exception, TvauditError) and "changes no weight" in str(res.exception)
    assert not (tmp_path / "o.safetensors").exists()
    (tmp_path / "edit.yaml").write_text(f"op: negate\ngoal: {ckpt['goal']}\nvectors: [{ckpt['tau_part']}]\n"
                                        "components: [proprio_projector]\n")
    res = runner.invoke(app, ["edit", "apply", str(tmp_path / "edit.yaml"), "-o", str(tmp_path / "o.safetensors"),
                              "--strict"])
    assert isinstance(res.exception, TvauditError) and "changes no weight" in str(res.exception)
    assert not (tmp_path / "o.safetensors").exists()


def test_vector_into_unwritable_dir_is_a_clear_error(ckpt, expert, unwritable_dir):
    res = runner.invoke(app, ["vector", str(expert), str(ckpt["base"]),
                              "-o", str(unwritable_dir / "tau.safetensors")])
    assert isinstance(res.exception, TvauditError) and "cannot write the output there" in str(res.exception)
    assert list(unwritable_dir.iterdir()) == []
