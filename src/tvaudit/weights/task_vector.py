"""tau_i = theta_exp_i - theta_base, computed lazily per tensor in float32, keyed like theta_base.

The expert may be a full checkpoint in any layout (tau over every floating
key), a PEFT LoRA adapter dir (tau over the adapted keys and modules_to_save),
or a MergeVLA / OpenVLA-OFT expert dir, `lora_adapter/` plus head .pt files
(adapter deltas for the VLM plus head differences). All keys and shapes are
checked against the base before anything is computed. Degenerate input that is cheap to
see without reading tensors is reported here: an expert stored in another dtype than the base
(a TvauditWarning) and an expert that is the base's own files (a zero tau: a warning, or
TvauditError with strict=True); `write_task_vector` also checks the norm it streams.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import torch

from tvaudit.errors import TvauditError, TvauditWarning, warn_or_raise
from tvaudit.files import same_file
from tvaudit.weights.composite import PrefixedSource
from tvaudit.weights.layouts import ADAPTER_CONFIG, ADAPTER_SUBDIR, as_source, head_checkpoints, open_checkpoint
from tvaudit.weights.lora import AdapterFullTensors, LoraAdapter, is_peft_adapter
from tvaudit.weights.pt import PtFile
from tvaudit.weights.source import TensorInfo, TensorSource
from tvaudit.weights.validate import check_finite, check_same_keys, check_shapes, check_subset


class TaskVectorSource(TensorSource):
    """tau per key: sum of (full_expert - base) over `full` parts and of the dense `deltas`, in float32.

    `same_files_as_base`: the expert is the base's own files, so tau is zero (open_task_vector said so).
    """

    def __init__(self, base: TensorSource, full: list[TensorSource], deltas: list[TensorSource], expert: Path):
        self.path = Path(expert)
        self.base = base
        self.same_files_as_base = False
        self.layout = base.layout  # keyed like the base, so the base's component map applies
        self.parts_full, self.parts_delta = full, deltas
        self._full: dict[str, TensorSource] = {}
        for part in full:
            for key in part.keys():
                if key in self._full:
                    raise TvauditError(f"{self.path}: {key!r} is saved both in {self._full[key].path} and {part.path}")
                self._full[key] = part
        self._deltas: dict[str, list[TensorSource]] = {}
        for part in deltas:
            for key in part.keys():
                self._deltas.setdefault(key, []).append(part)
        for part in [*full, *deltas]:
            check_subset(part, base, f"expert part {part.path.name}", "base")
            check_shapes(part, base, f"expert part {part.path.name}", "base")
        self.skipped = sorted(k for k in self._full if not _floating(base.info(k).dtype))
        for key in self.skipped:
            del self._full[key]  # integer buffers (counters, ids) have no task-vector meaning
        self._keys = sorted(set(self._full) | set(self._deltas))
        self._warn_dtype_mismatch()

    def _warn_dtype_mismatch(self) -> None:
        # e.g. an fp16 expert against an fp32 base: tau then also holds the expert's rounding error
        diff = [(k, self._full[k].info(k).dtype, self.base.info(k).dtype) for k in sorted(self._full)]
        diff = [d for d in diff if d[1] != d[2]]
        if diff:
            key, e, b = (str(x).removeprefix("torch.") for x in diff[0])
            warnings.warn(
                f"{self.path}: {len(diff)} expert tensors are stored in another dtype than in the base "
                f"{self.base.path} "
                f"(first: {key!r}, {e} vs {b}); tau = expert - base then also holds the rounding between the two "
                "precisions. Build the expert and the base at the same precision",
                TvauditWarning,
                stacklevel=4,
            )

    def keys(self) -> list[str]:
        return self._keys

    def info(self, key: str) -> TensorInfo:
        if key not in self._full and key not in self._deltas:
            raise self._missing(key)
        return TensorInfo(tuple(self.base.info(key).shape), torch.float32)

    def get(self, key: str) -> torch.Tensor:
        if key not in self._full and key not in self._deltas:
            raise self._missing(key)
        tau = None
        if key in self._full:
            tau = self._full[key].get(key).to(torch.float32)
            tau -= self.base.get(key).to(torch.float32)
        for part in self._deltas.get(key, []):
            delta = part.get(key)
            tau = delta if tau is None else tau.add_(delta)
        check_finite(tau, key, f"task vector {self.path} - {self.base.path}")
        return tau

    def files(self) -> list[Path]:
        parts = [*self.parts_full, *self.parts_delta, self.base]
        return list(dict.fromkeys(f for p in parts for f in p.files()))  # an adapter is both a full and a delta part

    def __contains__(self, key: str) -> bool:
        return key in self._full or key in self._deltas


def open_task_vector(expert: str | Path | TensorSource, base: str | Path | TensorSource,
                     strict: bool = False) -> TaskVectorSource:
    """tau = expert - base, lazily; every key and shape is checked against the base first.
    An expert that is the base's own files (tau = 0) warns, or raises TvauditError if strict."""
    base_src = as_source(base)
    if isinstance(expert, TensorSource):
        return _full_difference(expert, base_src, strict)
    path = Path(expert)
    if path.is_dir() and is_peft_adapter(path):
        adapter = LoraAdapter(path, base=base_src)
        return TaskVectorSource(base_src, [AdapterFullTensors(adapter)], [adapter], path)
    if path.is_dir() and (path / ADAPTER_SUBDIR / ADAPTER_CONFIG).is_file():
        # MergeVLA / OpenVLA-OFT expert: the adapter is the exact VLM update (preferred over merged weights).
        adapter = LoraAdapter(path / ADAPTER_SUBDIR, base=base_src)
        heads = head_checkpoints(path)
        if not heads:
            raise TvauditError(f"{path}: has {ADAPTER_SUBDIR}/ but no action_head--*checkpoint.pt")
        head_src = PrefixedSource([(f"{n}.", PtFile(f)) for n, f in heads.items()], path, layout="mergevla")
        return TaskVectorSource(base_src, [AdapterFullTensors(adapter), head_src], [adapter], path)
    return _full_difference(open_checkpoint(path), base_src, strict)


def _full_difference(expert: TensorSource, base: TensorSource, strict: bool) -> TaskVectorSource:
    check_same_keys(expert, base, "expert", "base")
    check_shapes(expert, base, "expert", "base")
    tau = TaskVectorSource(base, [expert], [], expert.path)
    if expert is base or _same_files(expert, base):
        warn_or_raise(f"{expert.path}: the expert is the base checkpoint itself ({base.path}); its task vector is zero",
                      strict)
        tau.same_files_as_base = True
    return tau


def _same_files(a: TensorSource, b: TensorSource) -> bool:
    fa, fb = a.files(), b.files()
    return bool(fa) and len(fa) == len(fb) and all(any(same_file(x, y) for y in fb) for x in fa)


def _floating(dtype: torch.dtype) -> bool:
    return dtype.is_floating_point or dtype.is_complex


class ExpertWeights(TensorSource):
    """theta_exp = theta_base + tau for every base key, each in the base dtype (an expert given as an adapter)."""

    def __init__(self, tau: TaskVectorSource):
        self.tau, self.base = tau, tau.base
        self.path, self.layout = tau.path, tau.base.layout

    def keys(self) -> list[str]:
        return self.base.keys()

    def info(self, key: str) -> TensorInfo:
        return self.base.info(key)

    def get(self, key: str) -> torch.Tensor:
        theta = self.base.get(key)
        if key not in self.tau:
            return theta
        return (theta.to(torch.float32) + self.tau.get(key)).to(theta.dtype)

    def files(self) -> list[Path]:
        return self.tau.files()

    def __contains__(self, key: str) -> bool:
        return key in self.base


def open_expert(expert: str | Path | TensorSource, base: str | Path | TensorSource) -> ExpertWeights:
    """The full weights of an expert given in any form open_task_vector reads (adapter, expert dir, checkpoint)."""
    return ExpertWeights(open_task_vector(expert, base))
