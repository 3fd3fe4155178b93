"""Every operator against an independent numpy computation on small mixed-dtype checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tvaudit.vectors import edit_to_file, parse_spec
from tvaudit.vectors.registry import derive_seed

from .conftest import INT_KEY, goal_dtypes, load_f32, np_edit

RTOL, ATOL = 1e-6, 1e-6


def run(ckpt, tmp_path, **fields):
    spec = parse_spec({"goal": ckpt["goal"], **fields})
    out = edit_to_file(spec, tmp_path / "out.safetensors")
    return load_f32(out)


def expect(ckpt, delta, dtypes=None):
    return np_edit(load_f32(ckpt["goal"]), dtypes or goal_dtypes(), delta)


def assert_same(got, want):
    assert set(got) == set(want)
    for k in want:
        g, w = got[k], want[k]
        if w.dtype.kind != "f":
            np.testing.assert_array_equal(g, w, err_msg=k)
        elif goal_dtypes()[k] == torch.bfloat16:
            # float32 rounding differences may flip a bf16 rounding: allow one bf16 ulp
            np.testing.assert_allclose(g, w, rtol=2 ** -7, atol=1e-6, err_msg=k)
        else:
            np.testing.assert_allclose(g, w, rtol=RTOL, atol=ATOL, err_msg=k)


def vec(ckpt, name):
    return load_f32(ckpt[name])


def test_single_negation(ckpt, tmp_path):
    t0 = vec(ckpt, "tau0")
    got = run(ckpt, tmp_path, op="negate", vectors=[ckpt["tau0"]], alpha=0.7)
    want = expect(ckpt, {k: -np.float32(0.7) * v for k, v in t0.items()})
    assert_same(got, want)
    np.testing.assert_array_equal(got[INT_KEY], np.arange(3))


def test_single_negation_fp32_goal_is_exact_to_rounding(ckpt, tmp_path):
    t0 = vec(ckpt, "tau0")
    g = load_f32(ckpt["goal"])
    got = run(ckpt, tmp_path, op="negate", vectors=[ckpt["tau0"]], alpha=1.0)
    k = "language_model.model.layers.0.mlp.up_proj.weight"
    np.testing.assert_array_equal(got[k], g[k] - t0[k])  # alpha = 1: one float32 subtraction


def test_multi_negation_default_alpha_is_alpha_single_over_sqrt_n(ckpt, tmp_path):
    t0, t1 = vec(ckpt, "tau0"), vec(ckpt, "tau1")
    got = run(ckpt, tmp_path, op="negate", vectors=[ckpt["tau0"], ckpt["tau1"]], alpha_single=1.2)
    a = 1.2 / np.sqrt(2)
    assert_same(got, expect(ckpt, {k: -a * (t0[k] + t1[k]) for k in t0}))


def test_partial_vector_leaves_other_keys_untouched(ckpt, tmp_path):
    tp = vec(ckpt, "tau_part")
    got = run(ckpt, tmp_path, op="negate", vectors=[ckpt["tau_part"]], alpha=1.0)
    want = expect(ckpt, {k: -v for k, v in tp.items()})
    assert_same(got, want)
    g = load_f32(ckpt["goal"])
    np.testing.assert_array_equal(got["projector.fc1.weight"], g["projector.fc1.weight"])


def test_sequential_negation(ckpt, tmp_path):
    t0, t2 = vec(ckpt, "tau0"), vec(ckpt, "tau2")
    got = run(ckpt, tmp_path, op="sequential_negate",
              steps=[{"vector": ckpt["tau0"], "alpha": 1.0}, {"vector": ckpt["tau2"], "alpha": 0.5}])
    assert_same(got, expect(ckpt, {k: -t0[k] - 0.5 * t2[k] for k in t0}))


def test_add(ckpt, tmp_path):
    t0 = vec(ckpt, "tau0")
    got = run(ckpt, tmp_path, op="add", vectors=[ckpt["tau0"]], alpha=2.0)
    assert_same(got, expect(ckpt, {k: 2.0 * v for k, v in t0.items()}))


@pytest.mark.parametrize("how", ["mean", "sum"])
def test_compose_onto_goal(ckpt, tmp_path, how):
    t0, t1 = vec(ckpt, "tau0"), vec(ckpt, "tau1")
    got = run(ckpt, tmp_path, op="compose", vectors=[ckpt["tau0"], ckpt["tau1"]], how=how)
    f = 0.5 if how == "mean" else 1.0
    assert_same(got, expect(ckpt, {k: f * (t0[k] + t1[k]) for k in t0}))


def test_compose_onto_base_uses_base_keys_and_dtypes(ckpt, tmp_path):
    t0, t1 = vec(ckpt, "tau0"), vec(ckpt, "tau1")
    base = load_f32(ckpt["base"])
    got = run(ckpt, tmp_path, op="compose", anchor="base", base=ckpt["base"], vectors=[ckpt["tau0"], ckpt["tau1"]])
    assert set(got) == set(base)
    for k in t0:
        np.testing.assert_allclose(got[k], base[k] + 0.5 * (t0[k] + t1[k]), rtol=RTOL, atol=ATOL)
    np.testing.assert_array_equal(got[INT_KEY], base[INT_KEY])


def np_ties(taus, density):
    trimmed = []
    for t in taus:
        flat = t.reshape(-1)
        k = int(density * flat.size)
        keep = np.zeros(flat.size, bool)
        keep[np.argsort(-np.abs(flat), kind="stable")[:k]] = True
        trimmed.append(np.where(keep, flat, 0).reshape(t.shape))
    T = np.stack(trimmed)
    elected = np.sign(T.sum(0))
    agree = (np.sign(T) == elected) & (T != 0)
    cnt = agree.sum(0)
    return np.where(cnt > 0, (T * agree).sum(0) / np.maximum(cnt, 1), 0)


@pytest.mark.parametrize("direction", ["add", "subtract"])
def test_ties(ckpt, tmp_path, direction):
    taus = [vec(ckpt, f"tau{i}") for i in range(3)]
    got = run(ckpt, tmp_path, op="ties", vectors=[ckpt[f"tau{i}"] for i in range(3)], density=0.3, alpha=0.8,
              direction=direction)
    s = 0.8 if direction == "add" else -0.8
    assert_same(got, expect(ckpt, {k: s * np_ties([t[k] for t in taus], 0.3) for k in taus[0]}))


def test_ties_hand_example():
    from tvaudit.vectors.ties import ties_merge

    a = torch.tensor([3.0, -1.0, 0.5, -4.0])
    b = torch.tensor([1.0, 2.0, -2.0, 1.0])
    # density 0.5 keeps a: [3, -4] at 0,3; b: [2, -2] at 1,2. Elected signs: +, +, -, -.
    got = ties_merge([a, b], 0.5)
    torch.testing.assert_close(got, torch.tensor([3.0, 2.0, -2.0, -4.0]))


def test_dare_drop_rescale_and_determinism(ckpt, tmp_path):
    t0, t1 = vec(ckpt, "tau0"), vec(ckpt, "tau1")
    fields = dict(op="dare", anchor="base", base=ckpt["base"], vectors=[ckpt["tau0"], ckpt["tau1"]], drop=0.5, seed=7)
    got = run(ckpt, tmp_path, **fields)
    base = load_f32(ckpt["base"])
    # rebuild the masks independently with the documented per-(seed, vector, key) seeding
    kept, total = 0, 0
    for k in t0:
        d = np.zeros_like(t0[k])
        for j, t in enumerate((t0, t1)):
            g = torch.Generator().manual_seed(derive_seed(7, j, k))
            keep = (torch.rand(t[k].shape, generator=g) >= 0.5).numpy()
            kept += keep.sum()
            total += keep.size
            d = d + np.where(keep, t[k], 0) / np.float32(0.5)
        np.testing.assert_allclose(got[k], base[k] + d, rtol=RTOL, atol=ATOL, err_msg=k)
    assert 0.35 < kept / total < 0.65
    # same seed, same bytes
    again = edit_to_file(parse_spec({"goal": ckpt["goal"], **fields}), tmp_path / "again.safetensors")
    assert again.read_bytes() == (tmp_path / "out.safetensors").read_bytes()


def test_dare_is_order_independent_and_seed_dependent(ckpt):
    from tvaudit.vectors.apply import plan_edit, open_source

    spec = parse_spec({"op": "dare", "goal": ckpt["goal"], "vectors": [ckpt["tau0"]], "drop": 0.9, "seed": 3})
    anchor, v = open_source(ckpt["goal"]), open_source(ckpt["tau0"])
    cmap = _all_component_map()
    plan = plan_edit(spec, anchor, [v], cmap)
    k = "action_head.model.fc1.weight"
    first = plan.delta(k)
    for other in reversed(plan.keys):
        plan.delta(other)
    torch.testing.assert_close(plan.delta(k), first, rtol=0, atol=0)
    spec2 = parse_spec({"op": "dare", "goal": ckpt["goal"], "vectors": [ckpt["tau0"]], "drop": 0.9, "seed": 4})
    assert not torch.equal(plan_edit(spec2, anchor, [v], cmap).delta(k), first)


def np_gram(vs, keys):
    return np.array([[sum(np.dot(a[k].ravel().astype(np.float64), b[k].ravel().astype(np.float64)) for k in keys)
                      for b in vs] for a in vs])


def test_retain_orthogonal_projection(ckpt, tmp_path):
    t0, t2, t1 = vec(ckpt, "tau0"), vec(ckpt, "tau2"), vec(ckpt, "tau1")
    got = run(ckpt, tmp_path, op="project", mode="retain_orthogonal", vectors=[ckpt["tau0"], ckpt["tau2"]],
              retain=[ckpt["tau1"]], alpha=1.0)
    keys = list(t0)
    r11 = np_gram([t1], keys)[0, 0]
    proj = {}
    for t in (t0, t2):
        c = sum(np.dot(t[k].ravel().astype(np.float64), t1[k].ravel()) for k in keys) / r11
        proj[id(t)] = {k: t[k] - c * t1[k] for k in keys}
    delta = {k: -(proj[id(t0)][k] + proj[id(t2)][k]) for k in keys}
    assert_same(got, expect(ckpt, delta))
    # the edit's delta is orthogonal to the retained vector (global inner product)
    d_sum = sum(np.dot(delta[k].ravel().astype(np.float64), t1[k].ravel()) for k in keys)
    assert abs(d_sum) < 1e-4 * np.sqrt(r11)


def test_mutual_orthogonal_projection(ckpt, tmp_path):
    t0, t2 = vec(ckpt, "tau0"), vec(ckpt, "tau2")
    got = run(ckpt, tmp_path, op="project", mode="mutual_orthogonal", vectors=[ckpt["tau0"], ckpt["tau2"]], alpha=0.5)
    keys = list(t0)
    G = np_gram([t0, t2], keys)
    p0 = {k: t0[k] - G[0, 1] / G[1, 1] * t2[k] for k in keys}
    p2 = {k: t2[k] - G[0, 1] / G[0, 0] * t0[k] for k in keys}
    assert_same(got, expect(ckpt, {k: -0.5 * (p0[k] + p2[k]) for k in keys}))


@pytest.mark.parametrize("match", ["global", "per_tensor"])
def test_random_direction_is_norm_matched(ckpt, tmp_path, match):
    from tvaudit.vectors.random import gaussian_like

    tp = vec(ckpt, "tau_part")
    got = run(ckpt, tmp_path, op="random", vector=ckpt["tau_part"], seed=11, match=match)
    g = load_f32(ckpt["goal"])
    rs = {k: gaussian_like(tp[k].shape, 11, k).numpy().astype(np.float64) for k in tp}
    if match == "global":
        s = np.sqrt(sum((tp[k].astype(np.float64) ** 2).sum() for k in tp) / sum((r ** 2).sum() for r in rs.values()))
        scale = {k: s for k in tp}
    else:
        scale = {k: np.sqrt((tp[k].astype(np.float64) ** 2).sum() / (rs[k] ** 2).sum()) for k in tp}
    assert_same(got, expect(ckpt, {k: (-scale[k] * rs[k]).astype(np.float32) for k in tp}))
    assert np.array_equal(got["projector.fc1.weight"], g["projector.fc1.weight"])  # outside tau's support


@pytest.mark.parametrize("op", ["negate", "add"])
def test_rel_norm_sign_probe(ckpt, tmp_path, op):
    # +/- tau0 at 1.0x ||tau0|| on an fp32 output: ||out - goal|| == ||tau0||
    t0 = vec(ckpt, "tau0")
    got = run(ckpt, tmp_path, op=op, vectors=[ckpt["tau0"]], alpha=3.0, rel_norm=1.0, dtype="float32")
    g = load_f32(ckpt["goal"])
    sign = -1 if op == "negate" else 1
    for k in t0:
        np.testing.assert_allclose(got[k], g[k] + sign * t0[k], rtol=1e-5, atol=1e-6)


def test_rel_norm_of_mean_composition(ckpt, tmp_path):
    t0, t1 = vec(ckpt, "tau0"), vec(ckpt, "tau1")
    got = run(ckpt, tmp_path, op="compose", vectors=[ckpt["tau0"], ckpt["tau1"]], rel_norm=0.71, dtype="float32")
    g = load_f32(ckpt["goal"])
    d = {k: 0.5 * (t0[k] + t1[k]) for k in t0}
    n0 = np.sqrt(sum((v.astype(np.float64) ** 2).sum() for v in t0.values()))
    nd = np.sqrt(sum((v.astype(np.float64) ** 2).sum() for v in d.values()))
    for k in t0:
        np.testing.assert_allclose(got[k], g[k] + d[k] * (0.71 * n0 / nd), rtol=1e-5, atol=1e-6)


def test_output_dtype_override(ckpt, tmp_path):
    from safetensors import safe_open

    spec = parse_spec({"op": "negate", "goal": ckpt["goal"], "vectors": [ckpt["tau0"]], "alpha": 1.0, "dtype": "float32"})
    out = edit_to_file(spec, tmp_path / "o.safetensors")
    with safe_open(str(out), framework="pt") as f:
        dts = {k: f.get_tensor(k).dtype for k in f.keys()}
    assert dts[INT_KEY] == torch.int64
    assert all(d == torch.float32 for k, d in dts.items() if k != INT_KEY)


def _all_component_map():
    from tvaudit.weights.components import component_map_for
    from tvaudit.weights.source import DictSource

    return component_map_for(DictSource({}))


def test_restriction_to_component_and_band(ckpt, tmp_path):
    t0 = vec(ckpt, "tau0")
    g = load_f32(ckpt["goal"])
    got = run(ckpt, tmp_path, op="negate", vectors=[ckpt["tau0"]], alpha=1.0, components=["vlm"], layers="1")
    touched = {k for k in t0 if k.startswith("language_model.model.layers.1.")}
    assert_same(got, expect(ckpt, {k: -t0[k] for k in touched}))
    for k in set(g) - touched:
        np.testing.assert_array_equal(got[k], g[k], err_msg=k)


def test_restriction_to_action_head_only(ckpt, tmp_path):
    t0 = vec(ckpt, "tau0")
    got = run(ckpt, tmp_path, op="negate", vectors=[ckpt["tau0"]], alpha=1.0, components="action_head")
    assert_same(got, expect(ckpt, {k: -t0[k] for k in t0 if k.startswith("action_head.")}))


def test_restricted_projection_uses_inner_products_over_selected_tensors(ckpt, tmp_path):
    t0, t2, t1 = vec(ckpt, "tau0"), vec(ckpt, "tau2"), vec(ckpt, "tau1")
    got = run(ckpt, tmp_path, op="project", mode="retain_orthogonal", vectors=[ckpt["tau0"], ckpt["tau2"]],
              retain=[ckpt["tau1"]], components=["action_head"])
    keys = [k for k in t0 if k.startswith("action_head.")]
    r11 = np_gram([t1], keys)[0, 0]
    delta = {}
    for k in keys:
        delta[k] = 0
        for t in (t0, t2):
            c = sum(np.dot(t[j].ravel().astype(np.float64), t1[j].ravel()) for j in keys) / r11
            delta[k] = delta[k] - (t[k] - c * t1[k])
    assert_same(got, expect(ckpt, delta))


def test_rel_norm_reference_is_the_full_vector(ckpt, tmp_path):
    # a band-restricted edit norm-matched to the FULL ||tau0||
    t0 = vec(ckpt, "tau0")
    got = run(ckpt, tmp_path, op="negate", vectors=[ckpt["tau0"]], alpha=1.0, components=["action_head"],
              rel_norm=1.0, dtype="float32")
    g = load_f32(ckpt["goal"])
    keys = [k for k in t0 if k.startswith("action_head.")]
    full = np.sqrt(sum((v.astype(np.float64) ** 2).sum() for v in t0.values()))
    part = np.sqrt(sum((t0[k].astype(np.float64) ** 2).sum() for k in keys))
    for k in keys:
        np.testing.assert_allclose(got[k], g[k] - t0[k] * (full / part), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    "fields",
    [
        {"op": "negate", "vectors": ["tau0", "tau1", "tau_part"], "alpha": 0.9},
        {"op": "ties", "vectors": ["tau0", "tau1"], "density": 0.4},
        {"op": "dare", "vectors": ["tau0"], "drop": 0.5, "seed": 2, "anchor": "base", "base": "base"},
        {"op": "negate", "vectors": ["tau0"], "alpha": 1.0, "dtype": "bfloat16"},
    ],
)
def test_block_boundaries_do_not_change_a_bit(ckpt, tmp_path, monkeypatch, fields):
    from tvaudit.vectors import blocks

    fields = {k: ([ckpt[x] for x in v] if k == "vectors" else ckpt[v] if k == "base" else v) for k, v in fields.items()}
    spec = parse_spec({"goal": ckpt["goal"], **fields})
    whole = edit_to_file(spec, tmp_path / "whole.safetensors").read_bytes()
    # blocks and sub-chunks that do not divide the tensor sizes (5, 40, 48, 64, 96, 128 elements)
    monkeypatch.setattr(blocks, "BLOCK", 40)
    monkeypatch.setattr(blocks, "SUB", 16)
    pieces = edit_to_file(spec, tmp_path / "pieces.safetensors").read_bytes()
    assert pieces == whole
