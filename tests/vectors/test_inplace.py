"""In-place apply on resident weights and bitwise-exact revert."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file

from tvaudit.errors import TvauditError
from tvaudit.vectors import VectorCache, apply_inplace, edit_to_file, parse_spec

from .conftest import load_f32


def resident(ckpt):
    model = torch.nn.Module()
    weights = {}
    for k, v in load_file(str(ckpt["goal"])).items():
        p = torch.nn.Parameter(v, requires_grad=v.is_floating_point())
        model.register_parameter(k.replace(".", "_"), p)
        weights[k] = p
    return model, weights


def snapshot(weights):
    return {k: v.detach().clone() for k, v in weights.items()}


def assert_bitwise(weights, snap):
    for k, v in weights.items():
        assert v.dtype == snap[k].dtype
        # compare raw bytes: bitwise, and NaN-safe
        assert torch.equal(v.detach().reshape(-1).view(torch.uint8), snap[k].reshape(-1).view(torch.uint8)), k


@pytest.mark.parametrize(
    "fields",
    [
        {"op": "negate", "vectors": ["tau0"], "alpha": 1.0},
        {"op": "negate", "vectors": ["tau0", "tau2"], "alpha_single": 1.0, "components": ["vlm"], "layers": "0"},
        {"op": "ties", "vectors": ["tau0", "tau1"], "density": 0.3, "direction": "subtract"},
        {"op": "project", "mode": "mutual_orthogonal", "vectors": ["tau0", "tau2"], "alpha": 0.5},
        {"op": "random", "vector": "tau_part", "seed": 1},
        {"op": "compose", "vectors": ["tau0", "tau1"], "anchor": "base", "base": "base", "rel_norm": 0.71},
    ],
)
def test_inplace_matches_file_edit_and_reverts_bitwise(ckpt, tmp_path, fields):
    def resolve(v):
        return [ckpt[x] for x in v] if isinstance(v, list) else ckpt.get(v, v) if isinstance(v, str) else v

    fields = {k: resolve(v) if k in ("vectors", "vector", "base") else v for k, v in fields.items()}
    spec = parse_spec(fields)
    model, weights = resident(ckpt)
    snap = snapshot(weights)
    edit = apply_inplace(weights, spec)
    from_file = load_f32(edit_to_file(spec.with_goal(ckpt["goal"]), tmp_path / "o.safetensors"))
    for k, want in from_file.items():
        w = weights[k].detach()
        # resident tensors keep their dtype: round the file's output to it
        want = torch.from_numpy(want).to(w.dtype)
        assert torch.equal(w, want), k
    assert edit.touched
    edit.revert()
    assert_bitwise(weights, snap)
    edit.revert()  # idempotent
    assert_bitwise(weights, snap)


def test_edit_is_visible_through_the_module_and_context_manager_reverts(ckpt):
    model, weights = resident(ckpt)
    k = "action_head.model.fc1.weight"
    p = dict(model.named_parameters())[k.replace(".", "_")]
    before = p.detach().clone()
    tau = load_file(str(ckpt["tau0"]))[k]
    with apply_inplace(weights, parse_spec({"op": "negate", "vectors": [ckpt["tau0"]], "alpha": 2.0})):
        torch.testing.assert_close(p.detach(), before - 2.0 * tau)
    assert torch.equal(p.detach(), before)


def test_alpha_sweep_reads_each_vector_tensor_once(ckpt, monkeypatch):
    from tvaudit.weights.source import SafetensorsFile

    calls = []
    orig = SafetensorsFile.get
    monkeypatch.setattr(SafetensorsFile, "get", lambda self, key: calls.append((self.path.name, key)) or orig(self, key))
    _, weights = resident(ckpt)
    snap = snapshot(weights)
    cache = VectorCache()
    for alpha in (0.25, 0.5, 1.0, 1.5):
        spec = parse_spec({"op": "negate", "vectors": [ckpt["tau0"]], "alpha": alpha})
        with apply_inplace(weights, spec, cache=cache):
            pass
        assert_bitwise(weights, snap)
    assert len(calls) == len(set(calls)) == len(load_file(str(ckpt["tau0"])))


def test_inplace_refuses_bad_vector_before_touching_weights(ckpt, tmp_path):
    from safetensors.torch import save_file

    _, weights = resident(ckpt)
    snap = snapshot(weights)
    bad = tmp_path / "bad.safetensors"
    save_file({"action_head.model.fc1.weight": torch.ones(3, 3)}, str(bad))
    with pytest.raises(TvauditError, match="shape mismatch"):
        apply_inplace(weights, parse_spec({"op": "negate", "vectors": [bad], "alpha": 1.0}))
    assert_bitwise(weights, snap)


def test_base_anchored_inplace_keeps_large_integer_buffers_exact(ckpt, tmp_path):
    from safetensors.torch import save_file

    from .conftest import INT_KEY

    base = load_file(str(ckpt["base"]))
    base[INT_KEY] = torch.tensor([2**40 + 1, 3, -(2**35) - 7])
    save_file(base, str(tmp_path / "base_big.safetensors"))
    _, weights = resident(ckpt)
    spec = parse_spec({"op": "compose", "anchor": "base", "base": tmp_path / "base_big.safetensors",
                       "vectors": [ckpt["tau0"]]})
    with apply_inplace(weights, spec):
        assert torch.equal(weights[INT_KEY], base[INT_KEY])


def test_what_the_edit_changed_matches_an_independent_computation(ckpt):
    import numpy as np

    from .conftest import bf16_to_f32

    _, weights = resident(ckpt)
    snap = snapshot(weights)
    spec = parse_spec({"op": "negate", "vectors": [ckpt["tau0"]], "alpha": 1.5, "components": ["vlm"], "layers": "1"})
    edit = apply_inplace(weights, spec)

    def f64(t):  # through numpy, bf16 widened from its bit pattern
        t = t.detach()
        return (bf16_to_f32(t.view(torch.int16).numpy()) if t.dtype == torch.bfloat16 else t.numpy()).astype(np.float64)

    diff = {k: f64(weights[k]) - f64(snap[k]) for k in weights if weights[k].is_floating_point()}
    assert edit.changed_keys == {k for k, d in diff.items() if np.any(d != 0)} == {
        "language_model.model.layers.1.mlp.up_proj.weight", "language_model.model.layers.1.self_attn.q_proj.weight"}
    assert edit.changed
    assert edit.delta_sq_norm == pytest.approx(sum((d ** 2).sum() for d in diff.values()), rel=1e-12)
    edit.revert()


@pytest.mark.parametrize("dtype, goal, tau, base_anchored", [
    (torch.float32, 3e38, -3e38, False),  # the fused float32 add overflows
    (torch.bfloat16, float(torch.finfo(torch.bfloat16).max), -2e36, False),  # finite in float32, inf in bf16
    (torch.float16, 1.0, -1e6, False),  # finite in float32, inf in fp16
    (torch.float16, 0.0, -1e6, True),  # base (fp32) + tau, rounded to the resident fp16
])
def test_inplace_edit_that_makes_weights_non_finite_is_reverted_and_refused(tmp_path, dtype, goal, tau, base_anchored):
    from safetensors.torch import save_file

    weights = {"a": torch.linspace(-1, 1, 6).to(dtype), "w": torch.full((5,), goal).to(dtype)}
    snap = snapshot(weights)
    save_file({"w": torch.full((5,), tau)}, str(tmp_path / "t.safetensors"))
    fields = {"op": "negate", "vectors": [tmp_path / "t.safetensors"], "alpha": 1.0}
    if base_anchored:
        save_file({"a": torch.zeros(6), "w": torch.zeros(5)}, str(tmp_path / "b.safetensors"))
        fields = {"op": "compose", "anchor": "base", "base": tmp_path / "b.safetensors", "how": "sum",
                  "vectors": [tmp_path / "t.safetensors"], "alpha": 1.0}
        save_file({"w": torch.full((5,), -tau)}, str(tmp_path / "t.safetensors"))  # compose adds tau
    with pytest.raises(TvauditError, match=f"makes tensor 'w' non-finite in {dtype}.*restored"):
        apply_inplace(weights, parse_spec(fields), cache=VectorCache())
    assert_bitwise(weights, snap)


@pytest.mark.parametrize("fields, as_bf16", [
    ({"vectors": ["tau0"], "alpha": 1e-9}, True),  # bf16 resident weights round 1e-9 * tau away
    ({"vectors": ["tau_part"], "alpha": 1.0, "components": ["proprio_projector"]}, False),  # no tau there
])
def test_inplace_edit_that_changes_nothing_warns_or_is_refused_in_strict_mode(ckpt, fields, as_bf16):
    from tvaudit.errors import TvauditWarning

    _, weights = resident(ckpt)
    if as_bf16:
        weights = {k: v.detach().to(torch.bfloat16) if v.is_floating_point() else v for k, v in weights.items()}
    snap = snapshot(weights)
    spec = parse_spec({"op": "negate", **{k: [ckpt[x] for x in v] if k == "vectors" else v for k, v in fields.items()}})
    with pytest.raises(TvauditError, match="the edit changes no weight"):
        apply_inplace(weights, spec, strict=True)
    assert_bitwise(weights, snap)
    with pytest.warns(TvauditWarning, match="negate edit of the resident weights: the edit changes no weight"):
        edit = apply_inplace(weights, spec)
    assert not edit.changed and edit.delta_sq_norm == 0.0 and edit.changed_keys == set()
    edit.revert()
    assert_bitwise(weights, snap)
