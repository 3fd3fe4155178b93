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
