"""Bad input: a clear TvauditError naming what and where, before anything is written."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file, save_file

from tvaudit.errors import TvauditError
from tvaudit.vectors import edit_to_file, load_spec, parse_spec, reversibility
from tvaudit.weights import open_checkpoint


def edit(ckpt, tmp_path, **fields):
    out = tmp_path / "out" / "o.safetensors"
    out.parent.mkdir(exist_ok=True)
    try:
        return edit_to_file(parse_spec({"goal": ckpt["goal"], **fields}), out)
    finally:
        if not out.exists():
            assert list(out.parent.iterdir()) == []


@pytest.mark.parametrize("alpha", [0.0, -1.0, float("nan")])
def test_alpha_must_be_positive(ckpt, tmp_path, alpha):
    with pytest.raises(TvauditError, match="alpha must be > 0"):
        edit(ckpt, tmp_path, op="negate", vectors=[ckpt["tau0"]], alpha=alpha)
    with pytest.raises(TvauditError, match="alpha must be > 0"):
        parse_spec({"op": "sequential_negate", "steps": [{"vector": "t", "alpha": alpha}]})


def test_unknown_component(ckpt, tmp_path):
    with pytest.raises(TvauditError, match="unknown component.*'vision'.*known: vlm"):
        edit(ckpt, tmp_path, op="negate", vectors=[ckpt["tau0"]], alpha=1.0, components=["vision"])


def test_absent_depth_band(ckpt, tmp_path):
    with pytest.raises(TvauditError, match="layers 5-7 do not exist"):
        edit(ckpt, tmp_path, op="negate", vectors=[ckpt["tau0"]], alpha=1.0, layers="5-7")


def test_bad_layer_text():
    with pytest.raises(TvauditError, match="layer"):
        parse_spec({"op": "negate", "vectors": ["t"], "alpha": 1.0, "layers": "a-b"})


def test_vector_with_extra_keys(ckpt, tmp_path):
    tau = load_file(str(ckpt["tau0"]))
    tau["language_model.model.layers.9.mlp.down_proj.weight"] = torch.zeros(2, 2)
    tau["language_model.model.layers.8.mlp.down_proj.weight"] = torch.zeros(2, 2)
    bad = tmp_path / "extra.safetensors"
    save_file(tau, str(bad))
    with pytest.raises(TvauditError, match=r"2 keys of task vector.*missing.*layers\.8\.mlp\.down_proj"):
        edit(ckpt, tmp_path, op="negate", vectors=[bad], alpha=1.0)


def test_base_with_missing_keys(ckpt, tmp_path):
    from tvaudit.vectors import VectorCache, apply_inplace

    base = load_file(str(ckpt["base"]))
    base.pop("projector.fc1.weight")
    bad = tmp_path / "base_missing.safetensors"
    save_file(base, str(bad))
    weights = load_file(str(ckpt["goal"]))
    with pytest.raises(TvauditError, match=r"1 keys only in the resident weights.*projector\.fc1\.weight"):
        apply_inplace(weights, parse_spec({"op": "compose", "anchor": "base", "base": bad, "vectors": [ckpt["tau0"]]}),
                      cache=VectorCache())


def test_shape_mismatch_names_key_and_both_shapes(ckpt, tmp_path):
    tau = load_file(str(ckpt["tau0"]))
    tau["projector.fc1.weight"] = torch.zeros(6, 8)
    bad = tmp_path / "shape.safetensors"
    save_file(tau, str(bad))
    with pytest.raises(TvauditError, match=r"shape mismatch for 'projector\.fc1\.weight'.*\(6, 8\).*\(8, 6\)"):
        edit(ckpt, tmp_path, op="negate", vectors=[bad], alpha=1.0)


def test_non_finite_vector_names_key_and_file(ckpt, tmp_path):
    tau = load_file(str(ckpt["tau0"]))
    tau["action_head.model.fc1.bias"][1] = float("inf")
    bad = tmp_path / "inf.safetensors"
    save_file(tau, str(bad))
    with pytest.raises(TvauditError, match=r"inf\.safetensors.*action_head\.model\.fc1\.bias.*non-finite"):
        edit(ckpt, tmp_path, op="negate", vectors=[bad], alpha=1.0)
    # also when only a first (global) pass reads it
    with pytest.raises(TvauditError, match="non-finite"):
        edit(ckpt, tmp_path, op="project", mode="mutual_orthogonal", vectors=[bad, ckpt["tau1"]])


def test_missing_and_truncated_inputs(ckpt, tmp_path):
    with pytest.raises(TvauditError, match="no such file"):
        edit(ckpt, tmp_path, op="negate", vectors=[tmp_path / "nope.safetensors"], alpha=1.0)
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(ckpt["tau0"].read_bytes()[:-10])
    with pytest.raises(TvauditError, match="truncated"):
        edit(ckpt, tmp_path, op="negate", vectors=[cut], alpha=1.0)


def test_spec_yaml_errors_name_file_and_field(tmp_path):
    p = tmp_path / "edit.yaml"
    p.write_text("op: ties\nvectors: [a.safetensors]\ndensity: 1.5\n")
    with pytest.raises(TvauditError, match=r"edit\.yaml.*ties\.density"):
        load_spec(p)
    p.write_text("op: negate\nvectors: [a.safetensors]\nalpha: 1\nbogus: 2\n")
    with pytest.raises(TvauditError, match=r"edit\.yaml.*bogus"):
        load_spec(p)
    p.write_text("op: shrink\n")
    with pytest.raises(TvauditError, match=r"edit\.yaml.*op"):
        load_spec(p)
    p.write_text("op: compose\nvectors: [a]\nanchor: base\n")
    with pytest.raises(TvauditError, match=r"edit\.yaml.*base"):
        load_spec(p)
    p.write_text("op: [\n")
    with pytest.raises(TvauditError, match=r"edit\.yaml.*YAML"):
        load_spec(p)


def test_spec_yaml_paths_are_relative_to_the_file_and_inputs_listed(tmp_path):
    (tmp_path / "sub").mkdir()
    p = tmp_path / "sub" / "edit.yaml"
    p.write_text("op: project\nmode: retain_orthogonal\ngoal: g.safetensors\nvectors: [t0.safetensors, t2.safetensors]\n"
                 "retain: [t1.safetensors]\nalpha: 0.5\n")
    spec = load_spec(p)
    d = tmp_path / "sub"
    assert spec.inputs() == [d / "g.safetensors", d / "t0.safetensors", d / "t2.safetensors", d / "t1.safetensors"]
    seq = parse_spec({"op": "sequential_negate", "goal": "g", "steps": [{"vector": "a", "alpha": 1}, {"vector": "b", "alpha": 2}]})
    assert [str(x) for x in seq.inputs()] == ["g", "a", "b"]
    comp = parse_spec({"op": "compose", "goal": "g", "anchor": "base", "base": "b", "vectors": ["a", "a"]})
    assert [str(x) for x in comp.inputs()] == ["b", "a"]  # the goal is not read by a base-anchored edit


def test_edit_to_file_needs_a_goal(ckpt, tmp_path):
    with pytest.raises(TvauditError, match="goal"):
        edit_to_file(parse_spec({"op": "negate", "vectors": [ckpt["tau0"]], "alpha": 1.0}), tmp_path / "o.safetensors")


def test_float32_overflow_is_refused(tmp_path):
    big = {"w": torch.full((4,), 3e38)}
    save_file(big, str(tmp_path / "g.safetensors"))
    save_file({"w": torch.full((4,), -3e38)}, str(tmp_path / "t.safetensors"))
    spec = parse_spec({"op": "negate", "goal": tmp_path / "g.safetensors", "vectors": [tmp_path / "t.safetensors"],
                       "alpha": 1.0})
    with pytest.raises(TvauditError, match="overflows float32 in tensor 'w'"):
        edit_to_file(spec, tmp_path / "o.safetensors")
    assert not (tmp_path / "o.safetensors").exists()


@pytest.mark.parametrize(
    "goal_dtype, goal_value, tau_value, fields, dtype_name",
    [
        (torch.float16, 1.0, -1.0, {"alpha": 1e6}, "float16"),  # finite in float32, inf in fp16
        (torch.bfloat16, torch.finfo(torch.bfloat16).max, -2e36, {"alpha": 1.0}, "bfloat16"),  # rounds past bf16's max
        (torch.float32, 1e5, 0.0, {"alpha": 1.0, "dtype": "float16"}, "float16"),  # the cast alone overflows
    ],
)
def test_output_that_overflows_its_dtype_is_refused(tmp_path, goal_dtype, goal_value, tau_value, fields, dtype_name):
    save_file({"w": torch.full((4,), goal_value).to(goal_dtype), "v": torch.ones(3).to(goal_dtype)},
              str(tmp_path / "g.safetensors"))
    save_file({"w": torch.full((4,), tau_value), "v": torch.zeros(3)}, str(tmp_path / "t.safetensors"))
    spec = parse_spec({"op": "negate", "goal": tmp_path / "g.safetensors", "vectors": [tmp_path / "t.safetensors"],
                       **fields})
    out = tmp_path / "out" / "o.safetensors"
    out.parent.mkdir()
    with pytest.raises(TvauditError, match=f"overflows {dtype_name} in tensor 'w'"):
        edit_to_file(spec, out)
    assert list(out.parent.iterdir()) == []


@pytest.mark.parametrize("alpha", [1e39, float("inf")])
def test_alpha_beyond_float32_is_refused_for_every_operator(ckpt, tmp_path, alpha):
    with pytest.raises(TvauditError, match="alpha must be > 0.*float32.*got"):
        edit(ckpt, tmp_path, op="negate", vectors=[ckpt["tau0"]], alpha=alpha)
    with pytest.raises(TvauditError, match="alpha must be > 0.*float32"):
        parse_spec({"op": "negate", "vectors": ["t"], "alpha_single": alpha})
    with pytest.raises(TvauditError, match="alpha must be > 0.*float32"):
        parse_spec({"op": "sequential_negate", "steps": [{"vector": "t", "alpha": alpha}]})
    for op, extra in [("add", {}), ("compose", {}), ("ties", {"density": 0.5}), ("dare", {"drop": 0.5, "seed": 0}),
                      ("project", {"mode": "mutual_orthogonal", "vectors": ["a", "b"]})]:
        with pytest.raises(TvauditError, match="alpha must be > 0.*float32"):
            parse_spec({"op": op, "vectors": ["t"], "alpha": alpha, **extra})
    with pytest.raises(TvauditError, match="alpha must be > 0.*float32"):
        parse_spec({"op": "random", "vector": "t", "seed": 0, "alpha": alpha})
    with pytest.raises(TvauditError, match="reversibility: alpha"):
        reversibility(open_checkpoint(ckpt["goal"]), open_checkpoint(ckpt["tau0"]), alpha)


def test_rel_norm_factor_beyond_float32_is_refused(ckpt, tmp_path):
    # ||delta|| = 1e39 ||tau_0||: the factor on tau_0 does not fit float32 (torch would raise mid-edit)
    with pytest.raises(TvauditError, match=r"effective factor -?1e\+39 .*does not fit float32"):
        edit(ckpt, tmp_path, op="negate", vectors=[ckpt["tau0"]], alpha=1.0, rel_norm=1e39)


def test_binary_edit_spec(tmp_path):
    p = tmp_path / "edit.yaml"
    p.write_bytes(b"op: negate\n\x93\xff\x00\x01")
    with pytest.raises(TvauditError, match=r"edit\.yaml: not a text file"):
        load_spec(p)


def test_existing_directory_as_output(ckpt, tmp_path):
    spec = parse_spec({"op": "negate", "goal": ckpt["goal"], "vectors": [ckpt["tau0"]], "alpha": 1.0})
    d = tmp_path / "outdir"
    d.mkdir()
    for force in (False, True):
        with pytest.raises(TvauditError, match="outdir is a directory"):
            edit_to_file(spec, d, force=force)
    assert list(d.iterdir()) == []


def test_unwritable_output_directory(ckpt, expert, unwritable_dir):
    from tvaudit.vectors import write_task_vector

    spec = parse_spec({"op": "negate", "goal": ckpt["goal"], "vectors": [ckpt["tau0"]], "alpha": 1.0})
    with pytest.raises(TvauditError, match="read_only: cannot write the output there .*Permission denied"):
        edit_to_file(spec, unwritable_dir / "o.safetensors")
    with pytest.raises(TvauditError, match="read_only: cannot write the output there"):
        write_task_vector(expert, ckpt["base"], unwritable_dir / "tau.safetensors")
    assert list(unwritable_dir.iterdir()) == []
