"""Tiny real checkpoints (MergeVLA-like key names, mixed bf16/fp32) for the edit tests."""

from __future__ import annotations

import builtins
import errno
import os
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file as load_safetensors
from safetensors.torch import save_file

from tvaudit.errors import TvauditWarning

# key -> (shape, goal dtype); int buffers are carried through unchanged
SHAPES = {
    "language_model.model.embed_tokens.weight": ((12, 8), torch.bfloat16),
    "language_model.model.layers.0.self_attn.q_proj.weight": ((8, 8), torch.bfloat16),
    "language_model.model.layers.0.mlp.up_proj.weight": ((16, 8), torch.float32),
    "language_model.model.layers.1.self_attn.q_proj.weight": ((8, 8), torch.bfloat16),
    "language_model.model.layers.1.mlp.up_proj.weight": ((16, 8), torch.float32),
    "projector.fc1.weight": ((8, 6), torch.float32),
    "action_head.model.fc1.weight": ((5, 8), torch.float32),
    "action_head.model.fc1.bias": ((5,), torch.float32),
    "proprio_projector.fc1.weight": ((8, 8), torch.float32),
}
INT_KEY = "action_head.model.step_buffer"


def make_tensors(seed: int, dtype_of=lambda k, d: d, scale: float = 1.0, keys=None) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        k: (torch.randn(shape, generator=g) * scale).to(dtype_of(k, dt))
        for k, (shape, dt) in SHAPES.items()
        if keys is None or k in keys
    }


def save(path: Path, tensors: dict[str, torch.Tensor]) -> Path:
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(path))
    return path


def load_f32(path: Path) -> dict[str, np.ndarray]:
    """Read a safetensors file with numpy only (bf16 widened through its bit pattern)."""
    from safetensors import safe_open

    out = {}
    with safe_open(str(path), framework="pt") as f:
        for k in f.keys():
            t = f.get_tensor(k)
            out[k] = bf16_to_f32(t.view(torch.int16).numpy()) if t.dtype == torch.bfloat16 else t.numpy()
    return out


def bf16_to_f32(bits_i16: np.ndarray) -> np.ndarray:
    return (bits_i16.astype(np.uint16).astype(np.uint32) << 16).view(np.float32)


def f32_to_bf16(x: np.ndarray) -> np.ndarray:
    """Round float32 to bfloat16 (nearest even) in numpy, returned as float32 values."""
    b = x.astype(np.float32).view(np.uint32).astype(np.uint64)
    b = (b + 0x7FFF + ((b >> 16) & 1)) & 0xFFFF0000
    return b.astype(np.uint32).view(np.float32)


@pytest.fixture
def ckpt(tmp_path):
    """goal (mixed bf16/fp32 + an int buffer), base, and three task vectors on disk."""
    goal = make_tensors(0)
    goal[INT_KEY] = torch.arange(3, dtype=torch.int64)
    base = make_tensors(1, dtype_of=lambda k, d: torch.float32)
    base[INT_KEY] = torch.arange(3, dtype=torch.int64)
    paths = {"goal": save(tmp_path / "goal.safetensors", goal), "base": save(tmp_path / "base.safetensors", base)}
    for i in range(3):
        tau = make_tensors(10 + i, dtype_of=lambda k, d: torch.float32, scale=0.1)
        paths[f"tau{i}"] = save(tmp_path / f"tau{i}.safetensors", tau)
    # a LoRA-like vector that covers only part of the keys
    part = [k for k in SHAPES if "layers.0" in k or k.startswith("action_head")]
    paths["tau_part"] = save(tmp_path / "tau_part.safetensors",
                             make_tensors(20, dtype_of=lambda k, d: torch.float32, scale=0.1, keys=part))
    return paths


def np_edit(goal: dict[str, np.ndarray], goal_dtypes: dict[str, torch.dtype], delta: dict[str, np.ndarray]):
    """Expected output: goal + delta in float32, rounded back to each goal tensor's dtype."""
    out = {}
    for k, g in goal.items():
        if k in delta:
            v = g.astype(np.float32) + delta[k].astype(np.float32)
            out[k] = f32_to_bf16(v) if goal_dtypes[k] == torch.bfloat16 else v
        else:
            out[k] = g
    return out


def goal_dtypes() -> dict[str, torch.dtype]:
    d = {k: dt for k, (_, dt) in SHAPES.items()}
    d[INT_KEY] = torch.int64
    return d


@pytest.fixture
def expert(ckpt, tmp_path):
    """theta_exp on disk: the base with one tensor moved, so tau = expert - base is not zero."""
    tensors = {k: v.clone() for k, v in load_safetensors(ckpt["base"]).items()}
    tensors["projector.fc1.weight"] += 1.0
    return save(tmp_path / "expert.safetensors", tensors)


@pytest.fixture
def unwritable_dir(tmp_path, monkeypatch):
    """A directory the user cannot create files in (mode 0555)."""
    d = tmp_path / "read_only"
    d.mkdir()
    d.chmod(0o555)
    if os.geteuid() == 0:  # root ignores mode bits: fail file creation in d as it fails for a user
        real_open = builtins.open

        def guarded(file, mode="r", *args, **kwargs):
            if isinstance(file, (str, os.PathLike)) and Path(file).parent == d and set(mode) & set("wxa+"):
                raise PermissionError(errno.EACCES, "Permission denied", str(file))
            return real_open(file, mode, *args, **kwargs)

        monkeypatch.setattr(builtins, "open", guarded)
    yield d
    d.chmod(0o755)


@pytest.fixture(autouse=True)
def _tvaudit_warnings_are_errors():
    """A valid input must not warn here; tests of the warnings use pytest.warns."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", TvauditWarning)
        yield
