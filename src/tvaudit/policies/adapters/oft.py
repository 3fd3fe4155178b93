"""MergeVLA / OpenVLA-OFT checkpoint dirs as a tvaudit EditablePolicy for LIBERO.

The dir holds the HF model with its remote code (config.json `auto_map`),
the processor (preprocessor_config.json `auto_map`), `action_head--*checkpoint.pt`
and `proprio_projector--*checkpoint.pt` (DDP state dicts) and
dataset_statistics.json. Inference follows the reference eval loop:

  images (agentview, wrist; already flipped and resized by the env) -> optional
  0.9-area center crop -> processor(prompt, image) (MergeVLA / VLA-Adapter: Qwen
  chat prompt; OpenVLA-OFT: "In: What action ...?\nOut:"), wrist pixel values
  concatenated on dim 1 -> proprio normalized to [-1, 1] with q01/q99 ->
  vla.predict_action(...) (the model un-normalizes with the stats set as
  vla.norm_stats: 0.5 (a + 1)(q99 - q01) + q01 where the mask is set) ->
  gripper g -> -sign(2g - 1) (binarize, then invert to LIBERO's convention).

The action head and proprio projector classes come from the OFT / MergeVLA
code (`prismatic` package) by default; any class with the same constructor
works. weights() keys follow tvaudit.weights.layouts ("mergevla"): VLM keys as
in the HF checkpoint, heads under `action_head.` / `proprio_projector.`.
"""

from __future__ import annotations

import json
from collections.abc import Callable, MutableMapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image

from tvaudit.errors import TvauditError
from tvaudit.observations import AGENTVIEW, PROPRIO, PROPRIO_DIM, WRIST
from tvaudit.policies.base import EditablePolicy
from tvaudit.refs import resolve
from tvaudit.weights.layouts import head_checkpoints
from tvaudit.weights.pt import load_pt_state_dict

STATS_FILE = "dataset_statistics.json"
ACTION_DIM = 7
CROP_AREA = 0.9  # the reference's center_crop scale (area fraction)


@dataclass(frozen=True)
class OFTConfig:
    prompt: str = "qwen"  # "qwen": MergeVLA / VLA-Adapter (Qwen2.5 VLM); "openvla": OpenVLA-OFT (Llama-2 VLM)
    image_size: int = 224
    chunk_size: int = 8
    num_images: int = 2  # agentview + wrist
    center_crop: bool = True
    unnorm_key: str | None = None  # default: the only key of dataset_statistics.json
    dtype: str = "bfloat16"
    device: str = "cuda"
    action_head_class: str = "prismatic.models.action_heads:L1RegressionActionHead"
    proprio_projector_class: str = "prismatic.models.projectors:ProprioProjector"
    action_head_kwargs: dict[str, Any] = field(default_factory=dict)  # e.g. MergeVLA's MoE head options


PROMPTS = {
    "openvla": "In: What action should the robot take to {}?\nOut:",
    "qwen": "<|im_start|>system\nYou are Qwen, created by Alibaba Cloud. You are a helpful assistant.<|im_end|>\n"
            "<|im_start|>user\nWhat action should the robot take to {}?<|im_end|>\n<|im_start|>assistant\n",
}
# where the MergeVLA / OpenVLA-OFT code keeps its HF classes, for dirs whose config has no auto_map
PRISMATIC_MODEL = "prismatic.extern.hf.modeling_prismatic:OpenVLAForActionPrediction"
PRISMATIC_PROCESSOR = "prismatic.extern.hf.processing_prismatic:PrismaticProcessor"


def prompt(instruction: str, style: str = "openvla") -> str:
    if style not in PROMPTS:
        raise TvauditError(f"prompt style {style!r}: choose one of {', '.join(PROMPTS)}")
    return PROMPTS[style].format(instruction.lower())


def center_crop(image: np.ndarray, area: float = CROP_AREA) -> np.ndarray:
    """Crop the central `area` fraction (sqrt(area) per side) and resize back (bilinear), uint8 HxWx3."""
    h, w = image.shape[:2]
    ch, cw = h * np.sqrt(area), w * np.sqrt(area)
    box = ((w - cw) / 2, (h - ch) / 2, (w + cw) / 2, (h + ch) / 2)
    return np.asarray(Image.fromarray(image).resize((w, h), Image.BILINEAR, box=box))


def normalize_proprio(proprio: np.ndarray, stats: dict) -> np.ndarray:
    """2 (x - q01) / (q99 - q01) - 1 where the mask is set, clipped to [-1, 1] (the reference's BOUNDS_Q99)."""
    low, high = np.asarray(stats["q01"], np.float64), np.asarray(stats["q99"], np.float64)
    mask = np.asarray(stats.get("mask", np.ones_like(low, dtype=bool)), bool)
    x = np.asarray(proprio, np.float64)
    return np.clip(np.where(mask, 2 * (x - low) / (high - low + 1e-8) - 1, x), -1.0, 1.0)


def gripper_to_env(actions: np.ndarray) -> np.ndarray:
    """Gripper g in [0, 1], 1 = open (the RLDS data) -> LIBERO's -1 = open, +1 = close: -sign(2g - 1)."""
    out = np.array(actions, dtype=np.float64, copy=True)
    out[..., -1] = -np.sign(2.0 * out[..., -1] - 1.0)
    return out


def read_stats(directory: Path, unnorm_key: str | None) -> tuple[dict, str]:
    path = directory / STATS_FILE
    try:
        stats = json.loads(path.read_text())
    except OSError as e:
        raise TvauditError(f"{path}: cannot read the action statistics ({e}); OFT / MergeVLA dirs ship it") from e
    if unnorm_key is None:
        if len(stats) != 1:
            raise TvauditError(f"{path} has statistics for {sorted(stats)}; pick one with unnorm_key")
        unnorm_key = next(iter(stats))
    if unnorm_key not in stats:
        raise TvauditError(f"{path}: no statistics for unnorm_key {unnorm_key!r}; it has {sorted(stats)}")
    for part in ("action", "proprio"):
        if not {"q01", "q99"} <= set(stats[unnorm_key].get(part, {})):
            raise TvauditError(f"{path}: {unnorm_key}.{part} needs q01 and q99")
    return stats, unnorm_key


def remote_class(directory: Path, config_file: str, kinds: Sequence[str], fallback: str | None = None) -> type:
    """The class named by `auto_map` in `config_file`, loaded from the dir's own code (trust_remote_code);
    without an auto_map entry, `fallback` ("module:Class", e.g. the installed prismatic code)."""
    from transformers.dynamic_module_utils import get_class_from_dynamic_module

    path = directory / config_file
    try:
        auto_map = json.loads(path.read_text()).get("auto_map", {})
    except (OSError, ValueError) as e:
        raise TvauditError(f"{path}: cannot read ({e})") from e
    for kind in kinds:
        if kind in auto_map:
            return get_class_from_dynamic_module(auto_map[kind], str(directory), local_files_only=True)
    if fallback is not None:
        try:
            return resolve(fallback)
        except TvauditError as e:
            raise TvauditError(f"{path}: auto_map names none of {list(kinds)} and {e}; install the MergeVLA / "
                               "OpenVLA-OFT code (`prismatic`) or add an auto_map with the modeling files") from None
    raise TvauditError(f"{path}: auto_map names none of {list(kinds)}; is this an OpenVLA-OFT / MergeVLA checkpoint?")


class OFTPolicy(EditablePolicy):
    action_dim = ACTION_DIM
    stochastic = False  # L1-regression head, greedy decoding: seeds and slots change nothing

    def __init__(self, vla: Any, processor: Any, action_head: torch.nn.Module, proprio_projector: torch.nn.Module,
                 stats: dict, unnorm_key: str, config: OFTConfig):
        self.vla, self.processor = vla, processor
        self.action_head, self.proprio_projector = action_head, proprio_projector
        self.config = config
        self.chunk_size = config.chunk_size
        self.unnorm_key = unnorm_key
        self.proprio_stats = stats[unnorm_key]["proprio"]
        self.vla.norm_stats = stats  # predict_action un-normalizes with these, as in the reference loop
        self._device = torch.device(config.device)
        self._dtype = getattr(torch, config.dtype)
        size = config.image_size
        self.obs_spec = {AGENTVIEW: ((size, size, 3), "uint8"), PROPRIO: ((PROPRIO_DIM,), "float32")}
        if config.num_images > 1:
            self.obs_spec[WRIST] = ((size, size, 3), "uint8")

    @classmethod
    def load(cls, directory: str | Path, config: OFTConfig | None = None,
             action_head_class: Callable[..., torch.nn.Module] | None = None,
             proprio_projector_class: Callable[..., torch.nn.Module] | None = None) -> OFTPolicy:
        directory = Path(directory)
        config = config or OFTConfig(device="cuda" if torch.cuda.is_available() else "cpu",
                                     dtype="bfloat16" if torch.cuda.is_available() else "float32")
        prompt(" ", config.prompt)  # an unknown prompt style fails before anything loads
        stats, unnorm_key = read_stats(directory, config.unnorm_key)
        heads = head_checkpoints(directory)
        missing = [m for m in ("action_head", "proprio_projector") if m not in heads]
        if missing:
            raise TvauditError(f"{directory}: no {' / '.join(m + '--*checkpoint.pt' for m in missing)}")
        dtype = getattr(torch, config.dtype)
        model_cls = remote_class(directory, "config.json", ("AutoModelForVision2Seq", "AutoModelForImageTextToText"),
                                 PRISMATIC_MODEL)
        vla = model_cls.from_pretrained(str(directory), dtype=dtype, local_files_only=True)
        if hasattr(vla, "vision_backbone") and hasattr(vla.vision_backbone, "set_num_images_in_input"):
            vla.vision_backbone.set_num_images_in_input(config.num_images)
        processor = remote_class(directory, "preprocessor_config.json", ("AutoProcessor",),
                                 PRISMATIC_PROCESSOR).from_pretrained(str(directory))
        head_cls = action_head_class or resolve(config.action_head_class)
        proj_cls = proprio_projector_class or resolve(config.proprio_projector_class)
        llm_dim = int(vla.llm_dim)
        action_head = head_cls(input_dim=llm_dim, hidden_dim=llm_dim, action_dim=ACTION_DIM, **config.action_head_kwargs)
        proprio_projector = proj_cls(llm_dim=llm_dim, proprio_dim=PROPRIO_DIM)
        for name, module in (("action_head", action_head), ("proprio_projector", proprio_projector)):
            try:
                module.load_state_dict(load_pt_state_dict(heads[name]))
            except RuntimeError as e:
                raise TvauditError(f"{heads[name]}: does not fit {type(module).__name__} ({e})") from e
        for module in (vla, action_head, proprio_projector):
            module.to(device=config.device, dtype=dtype).eval().requires_grad_(False)
        return cls(vla, processor, action_head, proprio_projector, stats, unnorm_key, config)

    def weights(self) -> MutableMapping[str, torch.Tensor]:
        out = dict(self.vla.state_dict(keep_vars=True))
        for prefix, module in (("action_head.", self.action_head), ("proprio_projector.", self.proprio_projector)):
            out.update({prefix + k: v for k, v in module.state_dict(keep_vars=True).items()})
        return out

    def _inputs(self, images: list[np.ndarray], text: str) -> dict[str, torch.Tensor]:
        per_image = []
        for image in images:
            if self.config.center_crop:
                image = center_crop(image)
            per_image.append(self.processor(text, Image.fromarray(image).convert("RGB")))
        inputs = {k: v for k, v in per_image[0].items()}
        if len(per_image) > 1:
            inputs["pixel_values"] = torch.cat([p["pixel_values"] for p in per_image], dim=1)
        return {k: v.to(self._device, self._dtype) if v.is_floating_point() else v.to(self._device) for k, v in inputs.items()}

    @torch.inference_mode()
    def predict(self, obs: dict[str, np.ndarray], instructions: Sequence[str],
                slots: Sequence[int] | None = None) -> np.ndarray:
        out = np.empty((len(instructions), self.chunk_size, ACTION_DIM), np.float32)
        for i, instruction in enumerate(instructions):  # the reference predict_action takes one sample
            images = [obs[AGENTVIEW][i]] + ([obs[WRIST][i]] if self.config.num_images > 1 else [])
            proprio = normalize_proprio(obs[PROPRIO][i], self.proprio_stats)
            actions, _ = self.vla.predict_action(
                **self._inputs(images, prompt(instruction, self.config.prompt)), unnorm_key=self.unnorm_key, do_sample=False,
                proprio=proprio, proprio_projector=self.proprio_projector, action_head=self.action_head,
            )
            actions = np.asarray(actions, np.float64)
            if actions.shape != (self.chunk_size, ACTION_DIM):
                raise TvauditError(f"predict_action returned {actions.shape}, expected ({self.chunk_size}, {ACTION_DIM})")
            out[i] = gripper_to_env(actions)
        return out
