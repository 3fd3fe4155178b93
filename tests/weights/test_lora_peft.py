"""PEFT LoRA dense deltas against PEFT's own merge_and_unload on small real torch models."""

import warnings

import pytest
import torch
import torch.nn as nn
from peft import LoraConfig, get_peft_model
from transformers import GPT2Config, GPT2Model
from transformers.pytorch_utils import Conv1D

from tvaudit.errors import TvauditError
from tvaudit.weights import LoraAdapter, open_expert, open_task_vector
from tvaudit.weights.synthetic import write_safetensors


class Tiny(nn.Module):
    """Linear (square and not), Conv1D (fan_in_fan_out), Conv2d, Embedding and a head."""

    def __init__(self):
        super().__init__()
        self.emb = nn.Embedding(11, 6)
        self.blocks = nn.ModuleList(
            nn.ModuleDict({"q": nn.Linear(6, 6), "up": nn.Linear(6, 5), "c": Conv1D(8, 6), "conv": nn.Conv2d(3, 4, 3)})
            for _ in range(2)
        )
        self.head = nn.Linear(6, 3)


def gpt2():
    return GPT2Model(GPT2Config(n_layer=2, n_embd=8, n_head=2, vocab_size=17, n_positions=16))


def merged_vs_tau(tmp_path, make_model, config, tweak=None):
    """Save base + adapter, merge with PEFT, and compare base + tau with the merged weights."""
    torch.manual_seed(0)
    model = make_model()
    base = {k: v.detach().clone() for k, v in model.state_dict().items()}
    write_safetensors(tmp_path / "base.safetensors", base)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        peft_model = get_peft_model(model, config)
        if tweak:
            tweak(peft_model)
        peft_model.save_pretrained(tmp_path / "adapter")
        merged = peft_model.merge_and_unload().state_dict()
    tau = open_task_vector(tmp_path / "adapter", tmp_path / "base.safetensors")
    assert set(merged) == set(base)
    changed = {k for k in base if not torch.equal(merged[k], base[k])}
    assert changed == set(tau.keys())  # tau holds exactly the keys the adapter changes
    for k in tau.keys():
        assert tau.info(k).dtype == torch.float32
        torch.testing.assert_close(base[k] + tau.get(k), merged[k], rtol=0, atol=1e-6)
    expert = open_expert(tmp_path / "adapter", tmp_path / "base.safetensors")
    assert expert.keys() == sorted(base)
    for k in base:
        torch.testing.assert_close(expert.get(k), merged[k], rtol=0, atol=1e-6)
    return tau


def test_plain_lora_linear_conv_embedding(tmp_path):
    cfg = LoraConfig(r=4, lora_alpha=8, target_modules=["q", "up", "conv", "emb"], init_lora_weights=False)
    tau = merged_vs_tau(tmp_path, Tiny, cfg)
    assert "emb.weight" in tau and "blocks.1.conv.weight" in tau
    adapter = LoraAdapter(tmp_path / "adapter")
    assert adapter.modules["blocks.0.q"].scale == 2.0
    assert adapter.modules["emb"].kind == "embedding"
    assert adapter.info("emb.weight").shape == (11, 6)


def test_rslora(tmp_path):
    cfg = LoraConfig(r=4, lora_alpha=6, use_rslora=True, target_modules=["q", "up"], init_lora_weights=False)
    merged_vs_tau(tmp_path, Tiny, cfg)
    assert LoraAdapter(tmp_path / "adapter").modules["blocks.0.up"].scale == pytest.approx(6 / 2)


def test_rank_and_alpha_patterns(tmp_path):
    # "q" matches blocks.*.q as a suffix; "blocks.1.up" only that module; PEFT's own matching rule decides.
    cfg = LoraConfig(
        r=4, lora_alpha=8, target_modules=["q", "up"], init_lora_weights=False,
        rank_pattern={"blocks.1.up": 2, "q": 3}, alpha_pattern={"blocks.0.q": 5},
    )
    merged_vs_tau(tmp_path, Tiny, cfg)
    mods = LoraAdapter(tmp_path / "adapter").modules
    assert (mods["blocks.0.q"].r, mods["blocks.0.q"].alpha) == (3, 5)
    assert (mods["blocks.1.q"].r, mods["blocks.1.q"].alpha) == (3, 8)
    assert (mods["blocks.1.up"].r, mods["blocks.0.up"].r) == (2, 4)


def test_fan_in_fan_out_gpt2_conv1d(tmp_path):
    # GPT2's c_attn (8 -> 24) and the square c_proj (8 -> 8) are Conv1D: weights stored (in, out).
    cfg = LoraConfig(r=2, lora_alpha=4, target_modules=["c_attn", "c_proj", "c_fc"], fan_in_fan_out=True,
                     init_lora_weights=False)
    tau = merged_vs_tau(tmp_path, gpt2, cfg)
    assert tau.info("h.0.attn.c_attn.weight").shape == (8, 24)


def test_mixed_linear_and_conv1d(tmp_path):
    # PEFT decides fan_in_fan_out per module type; with the base given, the reader does the same.
    cfg = LoraConfig(r=2, lora_alpha=4, target_modules=["up", "c"], init_lora_weights=False)
    merged_vs_tau(tmp_path, Tiny, cfg)


def test_gpt2_embedding(tmp_path):
    cfg = LoraConfig(r=2, lora_alpha=4, target_modules=["wte", "c_attn"], init_lora_weights=False)
    merged_vs_tau(tmp_path, gpt2, cfg)


def test_modules_to_save(tmp_path):
    def train_head(pm):
        head = pm.base_model.model.head.modules_to_save["default"]
        head.weight.data += 0.25
        head.bias.data -= 0.5

    cfg = LoraConfig(r=2, lora_alpha=4, target_modules=["q"], modules_to_save=["head"], init_lora_weights=False)
    tau = merged_vs_tau(tmp_path, Tiny, cfg, tweak=train_head)
    adapter = LoraAdapter(tmp_path / "adapter")
    assert adapter.full_keys() == ["head.bias", "head.weight"]
    torch.testing.assert_close(tau.get("head.bias"), torch.full((3,), -0.5), atol=1e-6, rtol=0)


def test_lora_bias(tmp_path):
    cfg = LoraConfig(r=2, lora_alpha=4, target_modules=["q"], lora_bias=True, init_lora_weights=False)

    def train_bias(pm):
        for i in range(2):
            pm.base_model.model.blocks[i]["q"].lora_B["default"].bias.data += 0.1 * (i + 1)

    tau = merged_vs_tau(tmp_path, Tiny, cfg, tweak=train_bias)
    assert "blocks.1.q.bias" in tau


def test_dora_refused(tmp_path):
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pm = get_peft_model(Tiny(), LoraConfig(r=2, lora_alpha=4, target_modules=["q"], use_dora=True))
        pm.save_pretrained(tmp_path / "dora")
    with pytest.raises(TvauditError, match="DoRA"):
        LoraAdapter(tmp_path / "dora")


def test_other_adapter_types_refused(tmp_path):
    from peft import IA3Config

    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pm = get_peft_model(Tiny(), IA3Config(target_modules=["q"], feedforward_modules=[]))
        pm.save_pretrained(tmp_path / "ia3")
    with pytest.raises(TvauditError, match="'IA3' is not supported; only PEFT LoRA"):
        LoraAdapter(tmp_path / "ia3")


def test_pattern_rule_is_peft_rule():
    from peft.utils.other import get_pattern_key

    from tvaudit.weights.lora import pattern_key

    patterns = {"q": 1, "layers.1.up": 2, r"layers\.[23]\.v": 3, "model.layers.0.k": 4, "xk": 5}
    modules = ["layers.0.q", "layers.0.xq", "q", "layers.1.up", "a.layers.1.up", "layers.11.up", "layers.2.v",
               "model.layers.3.v", "layers.4.v", "model.layers.0.k", "layers.0.k", "layers.0.xk", "layers.0.k.xk"]
    for m in modules:
        ours = pattern_key(patterns, m)
        assert patterns.get(ours, 0) == patterns.get(get_pattern_key(list(patterns), m), 0), m


def test_bin_adapter_equals_safetensors_adapter(tmp_path):
    cfg = LoraConfig(r=2, lora_alpha=4, target_modules=["q", "emb"], init_lora_weights=False)
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pm = get_peft_model(Tiny(), cfg)
        pm.save_pretrained(tmp_path / "st")
        pm.save_pretrained(tmp_path / "bin", safe_serialization=False)
    assert (tmp_path / "bin" / "adapter_model.bin").is_file()
    st, bn = LoraAdapter(tmp_path / "st"), LoraAdapter(tmp_path / "bin")
    assert st.keys() == bn.keys() == ["blocks.0.q.weight", "blocks.1.q.weight", "emb.weight"]
    for k in st.keys():
        assert torch.equal(st.get(k), bn.get(k))
    assert any(f.name == "adapter_model.bin" for f in bn.files())


class OpenVLALike(nn.Module):
    """The Prismatic key layout around a real (tiny) Qwen2 language model, plus OFT-style heads."""

    def __init__(self):
        super().__init__()
        from transformers import Qwen2Config, Qwen2ForCausalLM

        self.vision_backbone = nn.ModuleDict({"featurizer": nn.ModuleDict({"head": nn.Linear(6, 6)})})
        self.projector = nn.ModuleDict({"fc1": nn.Linear(6, 8), "fc2": nn.Linear(8, 8), "fc3": nn.Linear(8, 8)})
        self.language_model = Qwen2ForCausalLM(Qwen2Config(
            vocab_size=13, hidden_size=8, intermediate_size=16, num_hidden_layers=2, num_attention_heads=2,
            num_key_value_heads=1, tie_word_embeddings=False))
        self.action_queries = nn.Embedding(4, 8)


def test_mergevla_expert_dir_saved_by_peft(tmp_path):
    """An OFT / MergeVLA expert as the training scripts save it: PEFT lora_adapter/ + DDP head state dicts."""
    from tvaudit.weights import open_checkpoint, synthetic

    torch.manual_seed(0)
    vla = OpenVLALike()
    base_vlm = {k: v.detach().clone() for k, v in vla.state_dict().items()}
    head = nn.Sequential(nn.LayerNorm(8), nn.Linear(8, 7))
    proprio = nn.Sequential(nn.Linear(8, 8), nn.GELU(), nn.Linear(8, 8))
    base_dir, expert_dir = tmp_path / "base", tmp_path / "expert"
    synthetic.write_sharded(base_dir, base_vlm, 2)
    torch.save({f"module.{k}": v for k, v in head.state_dict().items()},
               base_dir / "action_head--0_checkpoint.pt")
    torch.save({f"module.{k}": v for k, v in proprio.state_dict().items()}, base_dir / "proprio_projector--0_checkpoint.pt")
    targets = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj", "fc1", "fc2", "fc3"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pm = get_peft_model(vla, LoraConfig(r=4, lora_alpha=8, target_modules=targets, init_lora_weights=False))
        pm.save_pretrained(expert_dir / "lora_adapter")
        merged = pm.merge_and_unload().state_dict()
    with torch.no_grad():
        for p in [*head.parameters(), *proprio.parameters()]:
            p.add_(0.05)
    torch.save({f"module.{k}": v for k, v in head.state_dict().items()}, expert_dir / "action_head--5_checkpoint.pt")
    torch.save({f"module.{k}": v for k, v in proprio.state_dict().items()},
               expert_dir / "proprio_projector--5_checkpoint.pt")

    tau = open_task_vector(expert_dir, base_dir)
    base = open_checkpoint(base_dir)
    assert base.layout == "mergevla" and tau.layout == "mergevla"
    changed = {k for k in base_vlm if not torch.equal(merged[k], base_vlm[k])}
    heads = {k for k in base.keys() if k.startswith(("action_head.", "proprio_projector."))}
    assert set(tau.keys()) == changed | heads
    for k in changed:
        torch.testing.assert_close(base_vlm[k] + tau.get(k), merged[k], rtol=0, atol=1e-6)
    for k in heads:
        torch.testing.assert_close(tau.get(k), torch.full(base.info(k).shape, 0.05), rtol=0, atol=1e-6)
