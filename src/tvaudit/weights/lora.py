"""PEFT LoRA adapters read as dense per-tensor deltas keyed like the base checkpoint.

A saved adapter (adapter_config.json + adapter_model.safetensors) holds, per
adapted module M, `base_model.model.M.lora_A.weight` (r x in) and
`.lora_B.weight` (out x r), or for embeddings `lora_embedding_A` (r x vocab)
and `lora_embedding_B` (dim x r). The dense delta of M.weight is the one PEFT
merges: scale * B @ A (transposed for fan_in_fan_out layers and for
embeddings), scale = alpha / r, or alpha / sqrt(r) with use_rslora, r and alpha
taken per module from rank_pattern / alpha_pattern with PEFT's own matching
rule. modules_to_save (and saved embedding layers) are full tensors, exposed
through full_keys() / get_full(). Everything is computed in float32.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import torch

from tvaudit.errors import TvauditError
from tvaudit.weights.pt import PtFile
from tvaudit.weights.source import SafetensorsFile, TensorInfo, TensorSource

CONFIG_NAME = "adapter_config.json"
WEIGHT_NAMES = ("adapter_model.safetensors", "adapter_model.bin")
PEFT_PREFIX = "base_model.model."
# init_lora_weights values that also rewrite the base weights at initialization: the
# adapter is then only meaningful on that rewritten base, unless PEFT converted it.
BASE_REWRITING_INITS = ("pissa", "olora", "corda", "loftq", "lora_ga", "astra")
# LoRA variants whose merged weight is not scale * B @ A on the original base.
UNSUPPORTED_FLAGS = {
    "use_dora": "DoRA (use_dora) rescales the merged weight by a learned magnitude, so it has no additive "
    "dense delta; negating or adding it as a task vector is not defined. Merge it into a full checkpoint "
    "(PEFT merge_and_unload) and use that as the expert",
    "use_qalora": "QALoRA (use_qalora) applies A to pooled inputs; merge it into a full checkpoint first",
    "alora_invocation_tokens": "activated LoRA (alora_invocation_tokens) only acts after its invocation "
    "tokens, so no dense weight delta represents it",
    "layer_replication": "layer_replication creates new layers that the base checkpoint does not have",
    "trainable_token_indices": "trainable_token_indices (trainable tokens) is not read yet; merge the adapter "
    "into a full checkpoint first",
    "target_parameters": "target_parameters (LoRA on raw nn.Parameters) is not read yet; merge the adapter "
    "into a full checkpoint first",
    "use_bdlora": "block-diagonal LoRA (use_bdlora) is not read yet; merge the adapter into a full checkpoint first",
}
# PEFT strips the adapter name ("default") when saving; hand-saved state dicts may keep it.
_FACTOR = re.compile(r"^(?P<module>.+)\.(?P<factor>lora_A|lora_B)(?:\.[^.]+)?\.(?P<param>weight|bias)$")
_EMBEDDING_FACTOR = re.compile(r"^(?P<module>.+)\.(?P<factor>lora_embedding_A|lora_embedding_B)(?:\.[^.]+)?$")
_FOREIGN_MARKERS = {
    "lora_magnitude_vector": "a DoRA magnitude vector (DoRA is refused: it has no additive dense delta)",
    "trainable_tokens_delta": "a trainable-tokens delta (not read yet)",
    "lora_E": "an AdaLoRA factor (only plain LoRA is read)",
    "lora_ranknum": "an AdaLoRA factor (only plain LoRA is read)",
}


@dataclass(frozen=True)
class LoraModule:
    """One adapted module: where its factors are and how its dense delta is formed."""

    name: str  # module path in the base model, e.g. language_model.model.layers.0.self_attn.q_proj
    kind: str  # "linear" | "embedding" | "conv"
    a_key: str
    b_key: str
    bias_key: str | None  # lora_B.bias (lora_bias=True): a delta of M.bias
    r: int
    alpha: float
    scale: float
    fan_in_fan_out: bool
    shape: tuple[int, ...]  # shape of the dense delta of M.weight


class LoraAdapter(TensorSource):
    """Dense float32 deltas of a PEFT LoRA adapter, one per adapted base key.

    `base` (optional) resolves fan_in_fan_out per module the way PEFT does when it
    loads the adapter (Conv1D layers always transpose, nn.Linear never): a module
    whose delta fits the base tensor only transposed is transposed. Without a base,
    the config's fan_in_fan_out applies to every linear module.
    """

    layout = "peft"

    def __init__(self, path: str | Path, base: TensorSource | None = None):
        self.path = Path(path)
        self.config_path = self.path / CONFIG_NAME
        if not self.config_path.is_file():
            raise TvauditError(f"{self.path}: not a PEFT adapter dir (no {CONFIG_NAME})")
        try:
            self.config: dict = json.loads(self.config_path.read_text())
        except (OSError, ValueError) as e:
            raise TvauditError(f"{self.config_path}: not readable JSON ({e})") from e
        self._check_config()
        self._weights = self._open_weights()
        modules, full = self._parse_keys(base)
        self.modules: dict[str, LoraModule] = modules
        self._deltas: dict[str, tuple[LoraModule, str]] = {}
        for m in modules.values():
            self._deltas[f"{m.name}.weight"] = (m, "weight")
            if m.bias_key is not None:
                self._deltas[f"{m.name}.bias"] = (m, "bias")
        self._full: dict[str, str] = full  # base key -> adapter key

    # -- parsing ---------------------------------------------------------------
    def _check_config(self) -> None:
        cfg, where = self.config, self.config_path
        peft_type = cfg.get("peft_type")
        if peft_type != "LORA":
            raise TvauditError(f"{where}: adapter type {peft_type!r} is not supported; only PEFT LoRA (peft_type LORA)")
        for flag, why in UNSUPPORTED_FLAGS.items():
            if cfg.get(flag):
                raise TvauditError(f"{where}: {flag} is set: {why}")
        init = cfg.get("init_lora_weights", True)
        if isinstance(init, str) and init.lower().startswith(BASE_REWRITING_INITS):
            raise TvauditError(
                f"{where}: init_lora_weights={init!r} rewrote the base weights when training started, so this "
                "adapter is a delta from that rewritten base, not from the original one. Save it again with PEFT's "
                "save_pretrained(..., path_initial_model_for_weight_conversion=...) to get a plain LoRA"
            )
        if not isinstance(cfg.get("r"), int) or cfg["r"] <= 0:
            raise TvauditError(f"{where}: r must be a positive integer, got {cfg.get('r')!r}")

    def _open_weights(self) -> TensorSource:
        for name in WEIGHT_NAMES:
            file = self.path / name
            if file.is_file():
                return SafetensorsFile(file) if name.endswith(".safetensors") else PtFile(file)
        raise TvauditError(f"{self.path}: no adapter weights (looked for {', '.join(WEIGHT_NAMES)})")

    def _parse_keys(self, base: TensorSource | None) -> tuple[dict[str, LoraModule], dict[str, str]]:
        factors: dict[str, dict[str, str]] = {}
        full: dict[str, str] = {}
        for key in self._weights.keys():
            for marker, what in _FOREIGN_MARKERS.items():
                if marker in key.split("."):
                    raise TvauditError(f"{self._weights.path}: key {key!r} is {what}")
            inner = key[len(PEFT_PREFIX):] if key.startswith(PEFT_PREFIX) else key
            m = _FACTOR.match(inner) or _EMBEDDING_FACTOR.match(inner)
            if m is None:
                full[_full_tensor_base_key(inner)] = key
                continue
            slot = m["factor"][-1] + (".bias" if m.groupdict().get("param") == "bias" else "")
            slot = ("emb_" if "embedding" in m["factor"] else "") + slot
            factors.setdefault(m["module"], {})[slot] = key
        modules = {name: self._module(name, slots, base) for name, slots in sorted(factors.items())}
        return modules, full

    def _module(self, name: str, slots: dict[str, str], base: TensorSource | None) -> LoraModule:
        where = self._weights.path
        embedding = "emb_A" in slots or "emb_B" in slots
        a_key = slots.get("emb_A" if embedding else "A")
        b_key = slots.get("emb_B" if embedding else "B")
        if a_key is None or b_key is None:
            raise TvauditError(f"{where}: module {name!r} has only one of its LoRA factors ({', '.join(slots.values())})")
        a, b = self._weights.info(a_key).shape, self._weights.info(b_key).shape
        r, alpha = self._rank_and_alpha(name)
        if embedding:
            kind, rank_a, rank_b = "embedding", a[0], b[-1]
            shape = (a[1], b[0]) if len(a) == 2 and len(b) == 2 else None
        elif len(a) == 2 and len(b) == 2:
            kind, rank_a, rank_b, shape = "linear", a[0], b[1], (b[0], a[1])
        elif len(a) > 2 and len(b) == len(a):
            if any(k != 1 for k in b[2:]) or b[1] != a[0]:
                raise TvauditError(
                    f"{where}: convolution module {name!r} has lora_B of shape {b}; only groups=1 convolutions "
                    "with a 1x1 lora_B are read"
                )
            kind, rank_a, rank_b, shape = "conv", a[0], b[1], (b[0], *a[1:])
        else:
            raise TvauditError(f"{where}: module {name!r} has LoRA factors of shapes {a} and {b}; not a LoRA pair")
        if shape is None or rank_a != rank_b:
            raise TvauditError(f"{where}: module {name!r}: factors of shapes {a} and {b} do not multiply")
        if rank_a != r:
            raise TvauditError(
                f"{self.config_path}: module {name!r} has rank {r} by the config (r / rank_pattern) but its "
                f"factors have rank {rank_a}; the config does not belong to these weights"
            )
        fan_in_fan_out = kind == "linear" and bool(self.config.get("fan_in_fan_out", False))
        if kind == "linear":
            fan_in_fan_out = _resolve_fan_in_fan_out(f"{name}.weight", shape, fan_in_fan_out, base)
            if fan_in_fan_out:
                shape = (shape[1], shape[0])
        bias_key = slots.get("B.bias")
        scale = alpha / math.sqrt(r) if self.config.get("use_rslora") else alpha / r
        return LoraModule(name, kind, a_key, b_key, bias_key, r, float(alpha), scale, fan_in_fan_out, tuple(shape))

    def _rank_and_alpha(self, module: str) -> tuple[int, float]:
        r, alpha = self.config["r"], self.config.get("lora_alpha", 8)
        rank_pattern = self.config.get("rank_pattern") or {}
        alpha_pattern = self.config.get("alpha_pattern") or {}
        r = rank_pattern.get(pattern_key(rank_pattern, module), r)
        alpha = alpha_pattern.get(pattern_key(alpha_pattern, module), alpha)
        return r, alpha

    # -- TensorSource ----------------------------------------------------------
    def keys(self) -> list[str]:
        return sorted(self._deltas)

    def info(self, key: str) -> TensorInfo:
        if key not in self._deltas:
            raise self._missing(key)
        module, param = self._deltas[key]
        if param == "bias":
            return TensorInfo(tuple(self._weights.info(module.bias_key).shape), torch.float32)
        return TensorInfo(module.shape, torch.float32)

    def get(self, key: str) -> torch.Tensor:
        """The dense float32 delta of base tensor `key`."""
        if key not in self._deltas:
            raise self._missing(key)
        module, param = self._deltas[key]
        if param == "bias":
            return self._weights.get(module.bias_key).to(torch.float32) * module.scale
        return dense_delta(
            self._weights.get(module.a_key).to(torch.float32),
            self._weights.get(module.b_key).to(torch.float32),
            module.kind,
            module.scale,
            module.fan_in_fan_out,
        )

    def files(self) -> list[Path]:
        return [self.config_path, *self._weights.files()]

    def __contains__(self, key: str) -> bool:
        return key in self._deltas

    # -- full tensors (modules_to_save) ---------------------------------------
    def full_keys(self) -> list[str]:
        """Base keys the adapter saves as full tensors (modules_to_save, saved embedding layers)."""
        return sorted(self._full)

    def full_info(self, key: str) -> TensorInfo:
        if key not in self._full:
            raise self._missing(key)
        return self._weights.info(self._full[key])

    def get_full(self, key: str) -> torch.Tensor:
        """A full tensor saved by the adapter, in its saved dtype."""
        if key not in self._full:
            raise self._missing(key)
        return self._weights.get(self._full[key])


def dense_delta(a: torch.Tensor, b: torch.Tensor, kind: str, scale: float, fan_in_fan_out: bool) -> torch.Tensor:
    """scale * B @ A in the orientation of the base weight (float32 in, float32 out)."""
    if kind == "conv":
        delta = torch.einsum("or,r...->o...", b.reshape(b.shape[0], b.shape[1]), a)
    else:
        delta = b @ a
        if kind == "embedding" or fan_in_fan_out:
            delta = delta.T
    return (delta * scale).contiguous()


def pattern_key(patterns, module: str) -> str | None:
    """The first rank_pattern / alpha_pattern key that applies to a module, by PEFT's rule:
    the key is a regex that must match a dot-aligned suffix of the module name
    ("q" matches "layers.0.q" but not "layers.0.xq"; "layers\\.[01]\\.q" matches a range)."""
    for key in patterns:
        if re.match(rf"(.*\.)?({key})$", module):
            return key
    return None


def _resolve_fan_in_fan_out(key: str, shape, configured: bool, base: TensorSource | None) -> bool:
    if base is None or key not in base:
        return configured
    want = tuple(base.info(key).shape)
    out_in, in_out = tuple(shape), (shape[1], shape[0])
    if want == (in_out if configured else out_in):
        return configured
    if want == (out_in if configured else in_out):
        return not configured
    return configured  # a real mismatch; the shape check reports it


def _full_tensor_base_key(inner: str) -> str:
    # PEFT saves modules_to_save without its wrapper; older or hand-made files may keep it.
    key = re.sub(r"\.modules_to_save\.[^.]+(?=\.)", "", inner)
    return re.sub(r"\.base_layer(?=\.)", "", key)


def is_peft_adapter(path: str | Path) -> bool:
    return (Path(path) / CONFIG_NAME).is_file()


class AdapterFullTensors(TensorSource):
    """The full tensors of an adapter (modules_to_save), keyed like the base."""

    def __init__(self, adapter: LoraAdapter):
        self.path = adapter.path
        self.layout = "peft"
        self._adapter = adapter

    def keys(self) -> list[str]:
        return self._adapter.full_keys()

    def info(self, key: str) -> TensorInfo:
        return self._adapter.full_info(key)

    def get(self, key: str) -> torch.Tensor:
        return self._adapter.get_full(key)

    def files(self) -> list[Path]:
        return self._adapter.files()

    def __contains__(self, key: str) -> bool:
        return key in self._adapter._full
