"""Tiny synthetic checkpoints in every layout tvaudit reads, with the real key names and nesting.

For tests, demos and benchmarks: shapes are tiny, values seeded. Key names follow
the real models: OpenVLA / MergeVLA (Prismatic VLM, MLPResNet action head,
proprio projector saved as DDP state dicts), LeRobot pi05 (PaliGemma + Gemma
expert, mixed bf16 / fp32) and SmolVLA, PEFT LoRA adapters as PEFT saves them.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import save_file

PEFT_PREFIX = "base_model.model."


def _randn(gen: torch.Generator, *shape: int, dtype: torch.dtype = torch.float32, std: float = 0.1) -> torch.Tensor:
    return (torch.randn(*shape, generator=gen) * std).to(dtype)


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# -- key sets of real models ---------------------------------------------------
def openvla_vlm_tensors(
    seed: int = 0, n_layers: int = 2, hidden: int = 8, vision_blocks: int = 1, dtype: torch.dtype = torch.float32
) -> dict[str, torch.Tensor]:
    """Prismatic / OpenVLA VLM keys: DINO + SigLIP featurizers, 3-layer projector, LLM, action queries."""
    g, t = _gen(seed), {}
    vis = 6
    for tower in ("featurizer", "fused_featurizer"):
        p = f"vision_backbone.{tower}."
        t[p + "patch_embed.proj.weight"] = _randn(g, vis, 3, 2, 2, dtype=dtype)
        t[p + "patch_embed.proj.bias"] = _randn(g, vis, dtype=dtype)
        for i in range(vision_blocks):
            b = f"{p}blocks.{i}."
            t[b + "norm1.weight"] = torch.ones(vis, dtype=dtype)
            t[b + "attn.qkv.weight"] = _randn(g, 3 * vis, vis, dtype=dtype)
            t[b + "attn.proj.weight"] = _randn(g, vis, vis, dtype=dtype)
            t[b + "mlp.fc1.weight"] = _randn(g, 2 * vis, vis, dtype=dtype)
            t[b + "mlp.fc2.weight"] = _randn(g, vis, 2 * vis, dtype=dtype)
        t[p + "norm.weight"] = torch.ones(vis, dtype=dtype)
    t["projector.fc1.weight"] = _randn(g, hidden, 2 * vis, dtype=dtype)
    t["projector.fc1.bias"] = _randn(g, hidden, dtype=dtype)
    t["projector.fc2.weight"] = _randn(g, hidden, hidden, dtype=dtype)
    t["projector.fc3.weight"] = _randn(g, hidden, hidden, dtype=dtype)
    vocab, inter = 11, 2 * hidden
    t["language_model.model.embed_tokens.weight"] = _randn(g, vocab, hidden, dtype=dtype)
    for i in range(n_layers):
        b = f"language_model.model.layers.{i}."
        for proj in ("q_proj", "k_proj", "v_proj", "o_proj"):
            t[b + f"self_attn.{proj}.weight"] = _randn(g, hidden, hidden, dtype=dtype)
        t[b + "mlp.gate_proj.weight"] = _randn(g, inter, hidden, dtype=dtype)
        t[b + "mlp.up_proj.weight"] = _randn(g, inter, hidden, dtype=dtype)
        t[b + "mlp.down_proj.weight"] = _randn(g, hidden, inter, dtype=dtype)
        t[b + "input_layernorm.weight"] = torch.ones(hidden, dtype=dtype)
        t[b + "post_attention_layernorm.weight"] = torch.ones(hidden, dtype=dtype)
    t["language_model.model.norm.weight"] = torch.ones(hidden, dtype=dtype)
    t["language_model.lm_head.weight"] = _randn(g, vocab, hidden, dtype=dtype)
    t["action_queries.weight"] = _randn(g, 4, hidden, dtype=dtype)
    return t


def action_head_tensors(seed: int = 0, n_blocks: int = 2, hidden: int = 8, action_dim: int = 7) -> dict[str, torch.Tensor]:
    """MergeVLA / OpenVLA-OFT L1RegressionActionHead (MLPResNet with cross-attention blocks), module keys."""
    g, t = _gen(seed), {}
    d_in = hidden * action_dim
    t["model.layer_norm1.weight"] = torch.ones(d_in)
    t["model.layer_norm1.bias"] = torch.zeros(d_in)
    t["model.fc1.weight"] = _randn(g, hidden, d_in)
    t["model.fc1.bias"] = _randn(g, hidden)
    for i in range(n_blocks):
        b = f"model.mlp_resnet_blocks.{i}."
        t[b + "ffn.0.weight"] = torch.ones(hidden)
        t[b + "ffn.0.bias"] = torch.zeros(hidden)
        t[b + "ffn.1.weight"] = _randn(g, hidden, hidden)
        t[b + "ffn.1.bias"] = _randn(g, hidden)
        for proj in ("q_proj_adapter", "k_adapter", "v_adapter", "q_proj_task", "k_task", "v_task", "o_proj"):
            t[b + f"{proj}.weight"] = _randn(g, hidden, hidden)
            t[b + f"{proj}.bias"] = _randn(g, hidden)
        t[b + "gating_factor"] = torch.zeros(1)
    t["model.layer_norm2.weight"] = torch.ones(hidden)
    t["model.layer_norm2.bias"] = torch.zeros(hidden)
    t["model.fc2.weight"] = _randn(g, action_dim, hidden)
    t["model.fc2.bias"] = _randn(g, action_dim)
    return t


def proprio_projector_tensors(seed: int = 0, proprio_dim: int = 8, hidden: int = 8) -> dict[str, torch.Tensor]:
    """OpenVLA-OFT ProprioProjector (fc1 -> GELU -> fc2), module keys."""
    g = _gen(seed)
    return {
        "fc1.weight": _randn(g, hidden, proprio_dim),
        "fc1.bias": _randn(g, hidden),
        "fc2.weight": _randn(g, hidden, hidden),
        "fc2.bias": _randn(g, hidden),
    }


def pi05_tensors(seed: int = 0, n_layers: int = 2, width: int = 8, expert_width: int = 4) -> dict[str, torch.Tensor]:
    """LeRobot pi05 keys: PaliGemma (vision tower + projector fp32, LM bf16, norms fp32), Gemma expert, projections."""
    g, t = _gen(seed), {}
    bf, f32 = torch.bfloat16, torch.float32
    pg = "model.paligemma_with_expert.paligemma.model."
    t[pg + "vision_tower.vision_model.embeddings.patch_embedding.weight"] = _randn(g, 6, 3, 2, 2, dtype=f32)
    t[pg + "vision_tower.vision_model.encoder.layers.0.self_attn.q_proj.weight"] = _randn(g, 6, 6, dtype=f32)
    t[pg + "vision_tower.vision_model.post_layernorm.weight"] = torch.ones(6)
    t[pg + "multi_modal_projector.linear.weight"] = _randn(g, width, 6, dtype=f32)
    t[pg + "language_model.embed_tokens.weight"] = _randn(g, 13, width, dtype=bf)
    ex = "model.paligemma_with_expert.gemma_expert.model."
    for i in range(n_layers):
        for prefix, w in ((f"{pg}language_model.layers.{i}.", width), (f"{ex}layers.{i}.", expert_width)):
            t[prefix + "self_attn.q_proj.weight"] = _randn(g, w, w, dtype=bf)
            t[prefix + "self_attn.o_proj.weight"] = _randn(g, w, w, dtype=bf)
            t[prefix + "mlp.up_proj.weight"] = _randn(g, 2 * w, w, dtype=bf)
            t[prefix + "mlp.down_proj.weight"] = _randn(g, w, 2 * w, dtype=bf)
            t[prefix + "input_layernorm.weight"] = torch.ones(w, dtype=f32)
    t[pg + "language_model.norm.weight"] = torch.ones(width, dtype=f32)
    t[ex + "norm.dense.weight"] = _randn(g, 2 * expert_width, expert_width, dtype=f32)
    for name, shape in (
        ("action_in_proj", (expert_width, 5)),
        ("action_out_proj", (5, expert_width)),
        ("time_mlp_in", (expert_width, expert_width)),
        ("time_mlp_out", (expert_width, expert_width)),
    ):
        t[f"model.{name}.weight"] = _randn(g, *shape, dtype=f32)
        t[f"model.{name}.bias"] = _randn(g, shape[0], dtype=f32)
    return t


def smolvla_tensors(seed: int = 0, n_layers: int = 2, width: int = 8, expert_width: int = 4) -> dict[str, torch.Tensor]:
    """LeRobot SmolVLA keys: SmolVLM (vision, connector, text model) + LM expert + projections."""
    g, t = _gen(seed), {}
    v = "model.vlm_with_expert.vlm.model."
    t[v + "vision_model.embeddings.patch_embedding.weight"] = _randn(g, 6, 3, 2, 2)
    t[v + "vision_model.encoder.layers.0.self_attn.q_proj.weight"] = _randn(g, 6, 6)
    t[v + "connector.modality_projection.proj.weight"] = _randn(g, width, 6)
    t[v + "text_model.embed_tokens.weight"] = _randn(g, 13, width)
    for i in range(n_layers):
        t[v + f"text_model.layers.{i}.self_attn.q_proj.weight"] = _randn(g, width, width)
        t[v + f"text_model.layers.{i}.mlp.up_proj.weight"] = _randn(g, 2 * width, width)
        e = f"model.vlm_with_expert.lm_expert.layers.{i}."
        t[e + "self_attn.q_proj.weight"] = _randn(g, expert_width, expert_width)
        t[e + "mlp.up_proj.weight"] = _randn(g, 2 * expert_width, expert_width)
    t["model.vlm_with_expert.lm_expert.norm.weight"] = torch.ones(expert_width)
    for name, shape in (
        ("state_proj", (width, 6)),
        ("action_in_proj", (expert_width, 6)),
        ("action_out_proj", (6, expert_width)),
        ("action_time_mlp_in", (expert_width, 2 * expert_width)),
        ("action_time_mlp_out", (expert_width, expert_width)),
    ):
        t[f"model.{name}.weight"] = _randn(g, *shape)
        t[f"model.{name}.bias"] = _randn(g, shape[0])
    return t


# -- writers -------------------------------------------------------------------
def write_safetensors(path: str | Path, tensors: dict[str, torch.Tensor], metadata: dict | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(path), metadata=metadata or {"format": "pt"})
    return path


def write_sharded(directory: str | Path, tensors: dict[str, torch.Tensor], n_shards: int) -> Path:
    """A Hugging Face sharded dir: model-0000k-of-0000N.safetensors + model.safetensors.index.json."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    keys = sorted(tensors)
    n_shards = max(1, min(n_shards, len(keys)))
    weight_map, total = {}, 0
    for s in range(n_shards):
        name = f"model-{s + 1:05d}-of-{n_shards:05d}.safetensors"
        part = {k: tensors[k] for k in keys[s::n_shards]}
        write_safetensors(directory / name, part)
        weight_map.update({k: name for k in part})
        total += sum(v.numel() * v.element_size() for v in part.values())
    index = {"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))}
    (directory / "model.safetensors.index.json").write_text(json.dumps(index, indent=2))
    return directory


def write_pt(path: str | Path, tensors: dict[str, torch.Tensor], ddp: bool = True) -> Path:
    """torch.save of a state dict, keys prefixed `module.` as a DDP-wrapped module saves them."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({(f"module.{k}" if ddp else k): v.clone() for k, v in tensors.items()}, path)
    return path


def write_lerobot_dir(
    directory: str | Path, tensors: dict[str, torch.Tensor] | None = None, policy_type: str = "pi05", seed: int = 0
) -> Path:
    """A LeRobot policy dir: config.json (with "type") + model.safetensors."""
    directory = Path(directory)
    if tensors is None:
        tensors = smolvla_tensors(seed) if policy_type == "smolvla" else pi05_tensors(seed)
    write_safetensors(directory / "model.safetensors", tensors)
    (directory / "config.json").write_text(json.dumps({"type": policy_type, "chunk_size": 4, "n_action_steps": 4}))
    return directory


def write_mergevla_base(
    directory: str | Path, seed: int = 0, n_shards: int = 1, n_layers: int = 2, hidden: int = 8, step: int = 0
) -> Path:
    """A MergeVLA / OpenVLA-OFT full-model dir: HF VLM weights + action head + proprio projector .pt files."""
    directory = Path(directory)
    vlm = openvla_vlm_tensors(seed, n_layers=n_layers, hidden=hidden)
    if n_shards > 1:
        write_sharded(directory, vlm, n_shards)
    else:
        write_safetensors(directory / "model.safetensors", vlm)
    (directory / "config.json").write_text(
        json.dumps({"architectures": ["OpenVLAForActionPrediction"], "model_type": "openvla"})
    )
    write_pt(directory / f"action_head--{step}_checkpoint.pt", action_head_tensors(seed + 100, hidden=hidden))
    write_pt(directory / f"proprio_projector--{step}_checkpoint.pt", proprio_projector_tensors(seed + 200, hidden=hidden))
    return directory


def lora_factors(
    base: dict[str, torch.Tensor], modules: list[str], r: int, seed: int, std: float = 0.1
) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Random (A: r x in, B: out x r) for linear modules of a base state dict (both factors non-zero)."""
    g, out = _gen(seed), {}
    for m in modules:
        rows, cols = base[f"{m}.weight"].shape
        out[m] = (_randn(g, r, cols, std=std), _randn(g, rows, r, std=std))
    return out


def write_peft_adapter(
    directory: str | Path,
    factors: dict[str, tuple[torch.Tensor, torch.Tensor]],
    r: int,
    lora_alpha: float,
    *,
    embedding_modules: tuple[str, ...] = (),
    modules_to_save: dict[str, torch.Tensor] | None = None,
    **config,
) -> Path:
    """A PEFT LoRA adapter dir as PEFT's save_pretrained writes it.

    factors: module path -> (A, B) in PEFT's saved orientation (linear: A r x in, B out x r;
    embedding modules: A r x vocab, B dim x r). modules_to_save: base key -> full tensor.
    Extra keyword arguments go into adapter_config.json (use_rslora, rank_pattern, ...).
    """
    directory = Path(directory)
    tensors = {}
    for m, (a, b) in factors.items():
        if m in embedding_modules:
            tensors[f"{PEFT_PREFIX}{m}.lora_embedding_A"] = a
            tensors[f"{PEFT_PREFIX}{m}.lora_embedding_B"] = b
        else:
            tensors[f"{PEFT_PREFIX}{m}.lora_A.weight"] = a
            tensors[f"{PEFT_PREFIX}{m}.lora_B.weight"] = b
    saved_modules = sorted({k.rsplit(".", 1)[0].rsplit(".", 1)[-1] for k in (modules_to_save or {})})
    for k, v in (modules_to_save or {}).items():
        tensors[PEFT_PREFIX + k] = v
    write_safetensors(directory / "adapter_model.safetensors", tensors)
    cfg = {
        "peft_type": "LORA",
        "r": r,
        "lora_alpha": lora_alpha,
        "target_modules": sorted({m.rsplit(".", 1)[-1] for m in factors}),
        "modules_to_save": saved_modules or None,
        "fan_in_fan_out": False,
        "use_rslora": False,
        "use_dora": False,
        "rank_pattern": {},
        "alpha_pattern": {},
        "bias": "none",
        "init_lora_weights": True,
        "lora_dropout": 0.0,
    }
    cfg.update(config)
    (directory / "adapter_config.json").write_text(json.dumps(cfg, indent=2))
    return directory


def write_mergevla_expert(
    directory: str | Path,
    base_dir: str | Path,
    seed: int = 1,
    r: int = 4,
    lora_alpha: float = 8,
    targets: tuple[str, ...] = ("q_proj", "v_proj", "down_proj"),
    step: int = 1000,
) -> Path:
    """A MergeVLA expert dir trained from `base_dir` (a write_mergevla_base dir): lora_adapter/ on the
    language model's `targets`, action head and proprio projector .pt files (DDP keys) = base + noise."""
    from tvaudit.weights.layouts import head_checkpoints, vlm_weights
    from tvaudit.weights.pt import load_pt_state_dict

    directory, base_dir = Path(directory), Path(base_dir)
    vlm = vlm_weights(base_dir)
    base = {k: vlm.get(k) for k in vlm.keys() if k.startswith("language_model.model.layers.")}
    modules = sorted({k[: -len(".weight")] for k in base if k.endswith(".weight") and k.split(".")[-2] in targets})
    write_peft_adapter(directory / "lora_adapter", lora_factors(base, modules, r, seed), r, lora_alpha,
                       target_modules=list(targets))
    g = _gen(seed + 1)
    for name, file in head_checkpoints(base_dir).items():
        state = load_pt_state_dict(file)
        trained = {k: v + _randn(g, *v.shape, std=0.01).to(v.dtype) for k, v in state.items()}
        write_pt(directory / f"{name}--{step}_checkpoint.pt", trained)
    (directory / "dataset_statistics.json").write_text(json.dumps({"libero_goal": {"action": {"q01": [0.0] * 7,
                                                                                          "q99": [1.0] * 7}}}))
    return directory
