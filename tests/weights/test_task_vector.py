"""open_task_vector on full checkpoints, PEFT adapters and MergeVLA expert dirs, against hand computation."""

import json

import numpy as np
import pytest
import torch

from tvaudit.errors import TvauditError
from tvaudit.weights import DictSource, open_checkpoint, open_task_vector, synthetic
from tvaudit.weights.pt import load_pt_state_dict
from tvaudit.weights.synthetic import write_safetensors, write_sharded


def f64(t):
    return t.to(torch.float64).numpy()


def test_full_checkpoint_difference_mixed_dtypes(tmp_path):
    base = synthetic.pi05_tensors(seed=0)
    exp = synthetic.pi05_tensors(seed=1)
    exp["model.step"] = base["model.step"] = torch.tensor([3], dtype=torch.int64)  # integer buffer: skipped
    b = synthetic.write_lerobot_dir(tmp_path / "base", base)
    e = write_sharded(tmp_path / "exp", exp, 3)  # a different layout with the same keys
    tau = open_task_vector(e, b)
    assert tau.layout == "lerobot"  # keyed like the base
    assert tau.skipped == ["model.step"]
    assert tau.keys() == sorted(k for k in base if k != "model.step")
    for k in tau.keys():
        got = tau.get(k)
        assert got.dtype == torch.float32 and tau.info(k).dtype == torch.float32
        np.testing.assert_allclose(f64(got), f64(exp[k]) - f64(base[k]), rtol=0, atol=1e-6)


def test_expert_source_in_memory():
    base = {"w": torch.ones(2, 2), "b": torch.zeros(2)}
    exp = {"w": torch.full((2, 2), 3.0), "b": torch.ones(2)}
    tau = open_task_vector(DictSource(exp), DictSource(base))
    assert torch.equal(tau.get("w"), torch.full((2, 2), 2.0)) and torch.equal(tau.get("b"), torch.ones(2))


def test_missing_and_extra_keys_counted_and_named(tmp_path):
    base = {f"k{i}": torch.zeros(2) for i in range(10)}
    exp = {f"k{i}": torch.zeros(2) for i in range(3, 12)}  # 3 missing (k0-k2), 2 extra (k10, k11)
    with pytest.raises(TvauditError) as e:
        open_task_vector(write_safetensors(tmp_path / "e.safetensors", exp),
                         write_safetensors(tmp_path / "b.safetensors", base))
    msg = str(e.value)
    assert "2 keys only in expert (first: k10, k11)" in msg
    assert "3 keys only in base (first: k0, k1, k2)" in msg
    assert "e.safetensors" in msg and "b.safetensors" in msg


def test_many_missing_keys_list_first_five(tmp_path):
    base = {f"k{i:02d}": torch.zeros(1) for i in range(20)}
    with pytest.raises(TvauditError, match=r"12 keys only in base \(first: k08, k09, k10, k11, k12, \.\.\. \(7 more\)\)"):
        open_task_vector(DictSource({k: v for k, v in base.items() if k < "k08"}), DictSource(base))


def test_shape_mismatch_names_key_and_both_shapes():
    base = {"a": torch.zeros(2, 3), "b": torch.zeros(4), "c": torch.zeros(1)}
    exp = {"a": torch.zeros(3, 2), "b": torch.zeros(5), "c": torch.zeros(1)}
    with pytest.raises(TvauditError) as e:
        open_task_vector(DictSource(exp, "exp"), DictSource(base, "base"))
    msg = str(e.value)
    assert "shape mismatch for 'a'" in msg and "(3, 2)" in msg and "(2, 3)" in msg
    assert "2 keys differ in shape" in msg


def test_non_finite_expert_value():
    base = {"a": torch.zeros(3)}
    exp = {"a": torch.tensor([0.0, float("nan"), float("inf")])}
    tau = open_task_vector(DictSource(exp, "exp"), DictSource(base, "base"))
    with pytest.raises(TvauditError, match="'a' has 2 non-finite values"):
        tau.get("a")


def peft_expert(tmp_path, base, **config):
    modules = ["layers.0.q", "layers.1.q"]
    factors = synthetic.lora_factors(base, modules, r=2, seed=5)
    emb_a, emb_b = torch.randn(2, 7), torch.randn(4, 2)  # lora_embedding_A: r x vocab, _B: dim x r
    factors["embed"] = (emb_a, emb_b)
    saved = {"head.weight": base["head.weight"] + 1.0}
    d = synthetic.write_peft_adapter(tmp_path / "adapter", factors, r=2, lora_alpha=3, embedding_modules=("embed",),
                                     modules_to_save=saved, **config)
    return d, factors, saved


def tiny_base():
    g = torch.Generator().manual_seed(0)
    return {
        "embed.weight": torch.randn(7, 4, generator=g),
        "layers.0.q.weight": torch.randn(4, 4, generator=g).to(torch.bfloat16),
        "layers.1.q.weight": torch.randn(4, 4, generator=g),
        "layers.1.q.bias": torch.randn(4, generator=g),
        "head.weight": torch.randn(3, 4, generator=g),
    }


@pytest.mark.parametrize("rslora", [False, True])
def test_peft_adapter_tau_by_hand(tmp_path, rslora):
    base = tiny_base()
    d, factors, saved = peft_expert(tmp_path, base, use_rslora=rslora)
    tau = open_task_vector(d, write_safetensors(tmp_path / "base.safetensors", base))
    assert tau.keys() == ["embed.weight", "head.weight", "layers.0.q.weight", "layers.1.q.weight"]
    scale = 3 / np.sqrt(2) if rslora else 3 / 2
    for m in ("layers.0.q", "layers.1.q"):
        a, b = (f64(x) for x in factors[m])
        np.testing.assert_allclose(f64(tau.get(f"{m}.weight")), scale * b @ a, rtol=1e-5, atol=1e-6)
    a, b = (f64(x) for x in factors["embed"])
    np.testing.assert_allclose(f64(tau.get("embed.weight")), scale * (b @ a).T, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(f64(tau.get("head.weight")), np.ones((3, 4)), atol=1e-6)


def test_peft_adapter_key_not_in_base(tmp_path):
    base = tiny_base()
    d, _, _ = peft_expert(tmp_path, base)
    del base["layers.1.q.weight"], base["embed.weight"]
    with pytest.raises(TvauditError, match=r"2 keys of expert part adapter .* missing from base .*embed.weight, layers.1.q.weight"):
        open_task_vector(d, DictSource(base, "base"))


def test_peft_adapter_shape_mismatch(tmp_path):
    base = tiny_base()
    d, _, _ = peft_expert(tmp_path, base)
    base["head.weight"] = torch.zeros(3, 5)
    with pytest.raises(TvauditError, match=r"shape mismatch for 'head.weight'.*\(3, 4\).*\(3, 5\)"):
        open_task_vector(d, DictSource(base, "base"))


def test_peft_config_rank_disagrees_with_factors(tmp_path):
    base = tiny_base()
    d, _, _ = peft_expert(tmp_path, base, rank_pattern={"layers.0.q": 3})
    with pytest.raises(TvauditError, match="'layers.0.q' has rank 3 by the config.*factors have rank 2"):
        open_task_vector(d, DictSource(base))


@pytest.mark.parametrize("flag,value,match", [
    ("use_dora", True, "DoRA"),
    ("init_lora_weights", "pissa_niter_4", "rewrote the base weights"),
    ("peft_type", "LOHA", "'LOHA' is not supported"),
])
def test_unsupported_adapters_refused(tmp_path, flag, value, match):
    d, _, _ = peft_expert(tmp_path, tiny_base())
    cfg = json.loads((d / "adapter_config.json").read_text())
    cfg[flag] = value
    (d / "adapter_config.json").write_text(json.dumps(cfg))
    with pytest.raises(TvauditError, match=match):
        open_task_vector(d, DictSource(tiny_base()))


def test_mergevla_expert_tau(mergevla_base, mergevla_expert):
    tau = open_task_vector(mergevla_expert, mergevla_base)
    base = open_checkpoint(mergevla_base)
    assert tau.layout == "mergevla"
    # LoRA deltas for the targeted LLM projections, head differences for every head tensor.
    vlm_keys = [k for k in tau.keys() if k.startswith("language_model.")]
    assert vlm_keys and all(k.split(".")[-2] in ("q_proj", "v_proj", "down_proj") for k in vlm_keys)
    assert len(vlm_keys) == 2 * 3
    head_keys = {k for k in base.keys() if k.startswith(("action_head.", "proprio_projector."))}
    assert head_keys <= set(tau.keys()) and set(tau.keys()) == set(vlm_keys) | head_keys
    ah_exp = load_pt_state_dict(next(mergevla_expert.glob("action_head--*")))
    ah_base = load_pt_state_dict(next(mergevla_base.glob("action_head--*")))
    for k, v in ah_exp.items():
        np.testing.assert_allclose(f64(tau.get(f"action_head.{k}")), f64(v) - f64(ah_base[k]), atol=1e-7)
    from safetensors.torch import load_file
    lora = load_file(mergevla_expert / "lora_adapter" / "adapter_model.safetensors")
    m = "language_model.model.layers.1.mlp.down_proj"
    a, b = (f64(lora[f"base_model.model.{m}.lora_{x}.weight"]) for x in "AB")
    np.testing.assert_allclose(f64(tau.get(f"{m}.weight")), (8 / 4) * b @ a, rtol=1e-5, atol=1e-7)


def test_mergevla_expert_against_base_without_heads(tmp_path, mergevla_expert):
    vlm_only = write_safetensors(tmp_path / "vlm.safetensors", synthetic.openvla_vlm_tensors(0))
    with pytest.raises(TvauditError, match="keys of expert part .* missing from base"):
        open_task_vector(mergevla_expert, vlm_only)


def test_adapter_name_kept_in_keys(tmp_path):
    base = tiny_base()
    a, b = torch.randn(2, 4), torch.randn(4, 2)
    d = tmp_path / "named"
    write_safetensors(d / "adapter_model.safetensors", {
        "base_model.model.layers.1.q.lora_A.default.weight": a,
        "base_model.model.layers.1.q.lora_B.default.weight": b,
    })
    (d / "adapter_config.json").write_text(json.dumps({"peft_type": "LORA", "r": 2, "lora_alpha": 2}))
    tau = open_task_vector(d, DictSource(base))
    assert tau.keys() == ["layers.1.q.weight"]
    np.testing.assert_allclose(f64(tau.get("layers.1.q.weight")), f64(b) @ f64(a), rtol=1e-5, atol=1e-6)


def test_open_expert_keeps_base_dtypes(mergevla_base, mergevla_expert):
    from tvaudit.weights import open_expert

    base = open_checkpoint(mergevla_base)
    expert = open_expert(mergevla_expert, mergevla_base)
    tau = open_task_vector(mergevla_expert, mergevla_base)
    assert expert.keys() == base.keys()
    for k in base.keys():
        got = expert.get(k)
        assert got.dtype == base.info(k).dtype
        want = base.get(k).to(torch.float32) + (tau.get(k) if k in tau else 0)
        torch.testing.assert_close(got, want.to(got.dtype))


def test_modules_to_save_wrapper_key_form(tmp_path):
    base = tiny_base()
    d = tmp_path / "old"
    write_safetensors(d / "adapter_model.safetensors", {
        "base_model.model.head.modules_to_save.default.weight": base["head.weight"] * 2,
    })
    (d / "adapter_config.json").write_text(json.dumps({"peft_type": "LORA", "r": 2, "lora_alpha": 2,
                                                       "modules_to_save": ["head"]}))
    tau = open_task_vector(d, DictSource(base))
    assert tau.keys() == ["head.weight"]
    torch.testing.assert_close(tau.get("head.weight"), base["head.weight"])


def test_foreign_adapter_tensor_refused(tmp_path):
    d = tmp_path / "tt"
    write_safetensors(d / "adapter_model.safetensors", {
        "base_model.model.embed.token_adapter.trainable_tokens_delta": torch.zeros(2, 4),
    })
    (d / "adapter_config.json").write_text(json.dumps({"peft_type": "LORA", "r": 2, "lora_alpha": 2}))
    with pytest.raises(TvauditError, match="trainable_tokens_delta.*trainable-tokens delta"):
        open_task_vector(d, DictSource(tiny_base()))


def test_task_vector_files_and_hash(tmp_path):
    base = tiny_base()
    d, _, _ = peft_expert(tmp_path, base)
    b = write_safetensors(tmp_path / "base.safetensors", base)
    tau = open_task_vector(d, b)
    names = [f.name for f in tau.files()]
    assert sorted(names) == ["adapter_config.json", "adapter_model.safetensors", "base.safetensors"]
    before = tau.sha256()
    assert before == open_task_vector(d, b).sha256()
    cfg = json.loads((d / "adapter_config.json").read_text())
    cfg["lora_alpha"] = 5
    (d / "adapter_config.json").write_text(json.dumps(cfg))
    assert open_task_vector(d, b).sha256() != before  # the scale is part of the input


@pytest.mark.parametrize("how", ["same path", "symlink", "hard link", "same object"])
def test_expert_that_is_the_base_warns_or_raises_in_strict_mode(tmp_path, how):
    import os

    from tvaudit.errors import TvauditWarning

    base = write_safetensors(tmp_path / "base.safetensors", tiny_base())
    expert = {"same path": base, "symlink": tmp_path / "sym.safetensors", "hard link": tmp_path / "hard.safetensors",
              "same object": None}[how]
    if how == "symlink":
        expert.symlink_to(base.name)
    elif how == "hard link":
        os.link(base, expert)
    base_arg = open_checkpoint(base) if how == "same object" else base
    expert_arg = base_arg if how == "same object" else expert
    with pytest.raises(TvauditError, match="the expert is the base checkpoint itself.*task vector is zero"):
        open_task_vector(expert_arg, base_arg, strict=True)
    with pytest.warns(TvauditWarning, match="task vector is zero"):
        tau = open_task_vector(expert_arg, base_arg)
    assert tau.same_files_as_base and all(not tau.get(k).any() for k in tau.keys())


def test_expert_in_another_dtype_than_the_base_warns(tmp_path):
    from tvaudit.errors import TvauditWarning

    base = tiny_base()
    exp = {k: (v + 0.5).to(torch.float16) if k == "head.weight" else v + 0.5 for k, v in base.items()}
    with pytest.warns(TvauditWarning, match=r"1 expert tensors are stored in another dtype.*'head\.weight'.*float16 vs "
                                            r"float32"):
        tau = open_task_vector(DictSource(exp), DictSource(base))
    np.testing.assert_allclose(f64(tau.get("head.weight")), f64(exp["head.weight"]) - f64(base["head.weight"]),
                               rtol=0, atol=1e-6)  # still computed, only flagged


def test_write_task_vector_of_an_identical_copy_warns_records_the_norm_and_strict_writes_nothing(tmp_path):
    from tvaudit.errors import TvauditWarning
    from tvaudit.vectors import manifest_path, write_task_vector

    base = tiny_base()
    b = write_safetensors(tmp_path / "base.safetensors", base)
    copy = write_safetensors(tmp_path / "copy.safetensors", base)
    out = tmp_path / "out" / "tau.safetensors"
    out.parent.mkdir()
    with pytest.raises(TvauditError, match="tau.safetensors: the task vector .*copy.safetensors.* is zero"):
        write_task_vector(copy, b, out, strict=True)
    assert list(out.parent.iterdir()) == []
    with pytest.warns(TvauditWarning, match="is zero"):
        write_task_vector(copy, b, out)
    assert json.loads(manifest_path(out).read_text())["params"]["norm"] == 0.0
    exp = {k: v * 3 for k, v in base.items()}
    e = write_safetensors(tmp_path / "exp.safetensors", exp)
    write_task_vector(e, b, out, force=True)  # no warning (they are errors in these tests)
    want = np.sqrt(sum(((f64(exp[k]) - f64(base[k])) ** 2).sum() for k in base))
    assert json.loads(manifest_path(out).read_text())["params"]["norm"] == pytest.approx(want, rel=1e-6)
