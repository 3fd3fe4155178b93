"""Execute an edit spec: streamed to a new checkpoint, or in place on resident weights.

Both paths share one plan: the selected keys, a per-key reader of the spec's task
vectors, and the operator's per-tensor delta (float32). Operators that need global
scalars (projections: the Gram matrix; `rel_norm`: the norm of the delta and of
tau_ref) get them from a first pass over the vectors; then the output is streamed
one tensor at a time, so memory stays around one tensor per input.
"""

from __future__ import annotations

import math
from collections.abc import Callable, MutableMapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from tvaudit.errors import TvauditError, warn_or_raise
from tvaudit.vectors import registry
from tvaudit.vectors.blocks import AppliedDelta, BlockReader, all_finite, check_finite, edited_blocks, tensor_blocks
from tvaudit.vectors.gram import accumulate_gram, sq_norm
from tvaudit.vectors.restrict import select_keys
from tvaudit.vectors.spec import FLOAT32_MAX, EditSpec, spec_params
from tvaudit.vectors.writer import (
    StreamingSafetensorsWriter,
    build_manifest,
    check_writable,
    file_hashes,
    write_manifest,
)
from tvaudit.weights.source import DictSource, TensorInfo, TensorSource
from tvaudit.weights.validate import check_same_keys, check_shapes, check_subset

_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def open_source(path: Path) -> TensorSource:
    from tvaudit.weights.layouts import open_checkpoint

    return open_checkpoint(Path(path))


class VectorCache:
    """Task vectors kept in memory as float32, so an alpha sweep reads each file once.

    Memory: the float32 size of every cached vector, on `device` (put it on the policy's
    device so a GPU sweep adds without host copies). Cached tensors are shared; the
    operators never modify their inputs.
    """

    def __init__(self, device: str | torch.device = "cpu") -> None:
        self.device = torch.device(device)
        self._sources: dict[Path, _CachedSource] = {}

    def source(self, path: str | Path) -> TensorSource:
        path = Path(path)
        if path not in self._sources:
            self._sources[path] = _CachedSource(open_source(path), self.device)
        return self._sources[path]

    def clear(self) -> None:
        self._sources.clear()


class _CachedSource(TensorSource):
    def __init__(self, inner: TensorSource, device: torch.device):
        self.inner, self.path, self.device = inner, inner.path, device
        self._t: dict[str, torch.Tensor] = {}

    def keys(self):
        return self.inner.keys()

    def info(self, key):
        return self.inner.info(key)

    def get(self, key):
        if key not in self._t:
            t = self.inner.get(key)
            check_finite(t, key, str(self.path))
            self._t[key] = (t.float() if t.is_floating_point() else t).to(self.device)  # ints stay exact
        return self._t[key]

    def files(self):
        return self.inner.files()

    def sha256(self):
        return self.inner.sha256()

    def __contains__(self, key):
        return key in self.inner


@dataclass
class EditPlan:
    """A prepared edit: what to add to each anchor tensor."""

    keys: list[str]  # every anchor key, in output order
    selected: list[str]  # keys whose delta may be non-zero
    delta: Callable[[str], torch.Tensor | None]  # key -> float32 delta (None: unchanged)
    add_to: Callable[[str, torch.Tensor], bool]  # add the delta into a float32 tensor; False if unchanged
    block_terms: Callable  # (key, {id(source): BlockReader}) -> the terms of key's edit, block-wise
    scale: float = 1.0  # rel_norm rescaling applied inside `delta`
    stats: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.selected_set = set(self.selected)


class BufferPool:
    """Reused read buffers, one per (source, shape, dtype), for sources that read natively into
    a buffer: filling warm memory is much cheaper than faulting in fresh pages per tensor. A
    tensor it returns is valid until the next read of the same source and shape."""

    def __init__(self) -> None:
        self._bufs: dict[tuple, torch.Tensor] = {}

    def read(self, source: TensorSource, key: str) -> torch.Tensor:
        if type(source).read_into is TensorSource.read_into:  # would copy from get(): no gain
            return source.get(key)
        info = source.info(key)
        slot = (id(source), tuple(info.shape), info.dtype)
        if slot not in self._bufs:
            self._bufs[slot] = torch.empty(info.shape, dtype=info.dtype)
        return source.read_into(key, self._bufs[slot])


def plan_edit(
    spec: EditSpec, anchor: TensorSource, vectors: list[TensorSource], component_map, pool: BufferPool | None = None
) -> EditPlan:
    """Validate the inputs against the anchor, select keys, run the first pass if needed.

    With a `pool`, vector tensors are read into its reused buffers: a tensor the plan hands
    out is then only valid until the plan reads the next key."""
    anchor_keys = anchor.keys()
    for v in {id(v): v for v in vectors}.values():
        check_subset(v, anchor, "task vector", "the checkpoint it edits")
        check_shapes(v, anchor, "task vector", "the checkpoint it edits", keys=v.keys())
    floating = [k for k in anchor_keys if anchor.info(k).dtype.is_floating_point]
    selected = select_keys(floating, component_map, spec.components, spec.layer_indices)

    def read(key: str, check: bool = True) -> list[torch.Tensor | None]:
        cache: dict[int, torch.Tensor] = {}
        out = []
        for v in vectors:
            if key not in v:
                out.append(None)
                continue
            if id(v) not in cache:
                t = pool.read(v, key) if pool is not None else v.get(key)
                if check and not isinstance(v, _CachedSource):  # a cache checks once, when it loads
                    check_finite(t, key, str(v.path))
                cache[id(v)] = t.float()
            out.append(cache[id(v)])
        return out

    op = registry.operator(spec.op)
    gram = None
    if op.needs_gram:
        gram = np.zeros((len(vectors), len(vectors)))
        for k in selected:
            accumulate_gram(gram, read(k))
    delta = op.build(spec, registry.Context(selected, read, gram))
    stats: dict = {"gram": gram.tolist() if gram is not None else None}
    scale = 1.0
    if spec.rel_norm is not None:
        scale = _rel_norm_scale(spec, selected, read, delta, vectors[spec.norm_ref], stats)
    _check_factors(spec, delta, scale)
    sel = set(selected)

    def delta_of(key: str) -> torch.Tensor | None:
        if key not in sel:
            return None
        d = delta.fn(key, read(key))
        return d.mul_(scale) if d is not None and scale != 1.0 else d

    def add_to(key: str, target: torch.Tensor) -> bool:
        if key not in sel:
            return False
        if delta.weights is None:
            d = delta_of(key)
            if d is not None:
                target.add_(d.to(target.device))
            return d is not None
        # linear operators: target += w_j * tau_j, fused, without materializing the delta
        changed = False
        for tau, w in zip(read(key), delta.weights):
            if tau is not None and w != 0:
                target.add_(tau.to(target.device), alpha=float(w * scale))
                changed = True
        return changed

    def block_terms(key: str, readers: dict[int, BlockReader]) -> list:
        """(block iterator, weight, source) per term of key's edit, for `edited_blocks`."""
        if key not in sel:
            return []
        if delta.weights is not None:
            merged: dict[int, list] = {}  # one term per distinct source (a vector may appear twice)
            for v, w in zip(vectors, delta.weights):
                if key in v and w != 0:
                    merged.setdefault(id(v), [v, 0.0])[1] += float(w * scale)
            return [(readers[id(v)].blocks(key), w, v) for v, w in merged.values()]
        d = delta_of(key)  # non-linear operators: the whole delta, its inputs checked when read
        if d is None:
            return []
        return [(tensor_blocks(d), 1.0, None)]

    return EditPlan(anchor_keys, selected, delta_of, add_to, block_terms, scale, stats)


def _rel_norm_scale(spec, selected, read, delta, ref: TensorSource, stats: dict) -> float:
    """||delta|| over the selected tensors and ||tau_ref|| over all of tau_ref's tensors."""
    delta_sq = sum(sq_norm(d) for k in selected if (d := delta.fn(k, read(k))) is not None)
    ref_sq = 0.0
    for k in ref.keys():
        t = ref.get(k)
        check_finite(t, k, str(ref.path))
        ref_sq += sq_norm(t.float())
    if delta_sq == 0:
        raise TvauditError(f"{spec.op}: the edit's delta is zero on the selected tensors; rel_norm cannot rescale it")
    stats.update(delta_norm=math.sqrt(delta_sq), ref_norm=math.sqrt(ref_sq))
    return spec.rel_norm * math.sqrt(ref_sq) / math.sqrt(delta_sq)


def _check_factors(spec, delta, scale: float) -> None:
    """The factors the float32 arithmetic multiplies by must be float32 numbers (a larger Python
    float makes torch raise mid-edit)."""
    factors = [scale] if delta.weights is None else [float(w) * scale for w in delta.weights]
    bad = [f for f in factors if not abs(f) <= FLOAT32_MAX]
    if bad:
        raise TvauditError(f"{spec.op}: the edit's effective factor {bad[0]:g} (alpha x rel_norm scaling) does not fit "
                           f"float32 (|factor| <= {FLOAT32_MAX:.4g}); lower alpha or rel_norm")


def _check_changed(applied: AppliedDelta, where: str, strict: bool) -> None:
    if not applied.changed:
        warn_or_raise(
            f"{where}: the edit changes no weight (its delta is zero as stored in the output dtype): an alpha so small "
            "that the rounding to the output dtype removes it, or components / layers that keep only tensors where "
            "the vectors are zero",
            strict,
        )


def _component_map(source: TensorSource):
    from tvaudit.weights.components import component_map_for

    return component_map_for(source)


def _out_dtype(spec: EditSpec, anchor_dtype: torch.dtype) -> torch.dtype:
    if spec.dtype is None or not anchor_dtype.is_floating_point:
        return anchor_dtype
    return _DTYPES[spec.dtype]


def edit_to_file(
    spec: EditSpec, out: str | Path, force: bool = False, component_map=None, strict: bool = False
) -> Path:
    """Apply `spec` to its anchor checkpoint and write OUT (+ OUT.manifest.json) atomically.

    Memory: plain safetensors inputs are streamed in 4 MiB blocks (a few blocks in memory,
    whatever the tensor size); other sources cost one reused buffer per distinct tensor
    shape; non-linear operators (ties, dare, random) also hold the current tensor's delta.

    Every check (keys, shapes, components, alpha, an output that exists or is one of the
    inputs) happens before the output is created, and the inputs are hashed before it is
    written; a non-finite value met while streaming (in an input, or after the cast to the
    output dtype) aborts and removes the temp file, so OUT is either complete or absent.
    An edit that changes no weight as written warns (TvauditWarning), or raises TvauditError
    with `strict` (then nothing is written); the manifest records how many tensors changed.
    """
    out = Path(out)
    anchor_path = spec.anchor_path()
    if anchor_path is None:
        raise TvauditError(f"{spec.op}: `goal:` (the checkpoint to edit) is required to write an edited checkpoint")
    anchor = open_source(anchor_path)
    sources = {p: open_source(p) for p in dict.fromkeys(spec.vector_paths())}
    vectors = [sources[p] for p in spec.vector_paths()]
    read = [anchor, *sources.values()]
    check_writable(out, force, inputs=[f for s in read for f in s.files()])
    pool = BufferPool()
    plan = plan_edit(spec, anchor, vectors, component_map or _component_map(anchor), pool)
    inputs = file_hashes(read)  # before writing (remembered across edits of the same inputs)
    entries = [(k, anchor.info(k).shape, _out_dtype(spec, anchor.info(k).dtype)) for k in plan.keys]
    readers = {id(s): BlockReader(s, pool) for s in read}
    scratch: dict = {}
    applied = AppliedDelta()
    try:
        with StreamingSafetensorsWriter(out, entries, metadata={"tvaudit_op": spec.op}, force=force) as w:
            for key, _shape, dtype in entries:
                terms = plan.block_terms(key, readers)
                w.write_parts(key, edited_blocks(readers[id(anchor)], key, terms, dtype, scratch, applied))
            _check_changed(applied, str(out), strict)  # strict: raised before the output is renamed into place
    finally:
        for r in readers.values():
            r.close()
    write_manifest(out, build_manifest(spec.op, inputs, _manifest_params(spec, plan, applied)))
    return out


def _manifest_params(spec: EditSpec, plan: EditPlan, applied: AppliedDelta) -> dict:
    params = spec_params(spec)
    params["effective_alpha"] = getattr(spec, "effective_alpha", getattr(spec, "alpha", None))
    params["n_selected_tensors"] = len(plan.selected)
    params["rel_norm_scale"] = plan.scale
    params.update({k: v for k, v in plan.stats.items() if v is not None})
    params["n_changed_tensors"] = len(applied.changed)  # 0: the output equals the anchor (in the output dtype)
    return params


class InPlaceEdit:
    """An edit applied to live weights; `revert()` restores them bitwise.

    What the edit changed, as the resident dtypes store it: `changed` is whether any weight
    differs from the anchor (False: the edit is a no-op, e.g. an alpha that the rounding to bf16
    removes), `changed_keys` names the tensors that differ and `delta_sq_norm` is
    ||edited - anchor||^2 (float64) over them; the anchor is the resident weights before the
    edit (theta_goal), or theta_base in the resident dtype for a base-anchored edit.

    Keeps a copy of every touched tensor (its dtype, its device): the memory cost is the
    size of the edited part of the model (all of it for a base-anchored edit). Stacked
    edits must be reverted in reverse order of application.
    """

    def __init__(self, weights: MutableMapping[str, torch.Tensor], originals: dict[str, torch.Tensor], plan: EditPlan,
                 applied: AppliedDelta | None = None):
        self.weights, self.plan = weights, plan
        self._originals: dict[str, torch.Tensor] | None = originals
        self.touched: list[str] = list(originals)
        applied = applied or AppliedDelta()
        self.delta_sq_norm: float = applied.sq_norm
        self.changed_keys: set[str] = applied.changed

    @property
    def changed(self) -> bool:
        return bool(self.changed_keys)

    @property
    def active(self) -> bool:
        return self._originals is not None

    def revert(self) -> None:
        if self._originals is None:
            return
        with torch.no_grad():
            for k, orig in self._originals.items():
                self.weights[k].copy_(orig)
        self._originals = None

    def __enter__(self) -> InPlaceEdit:
        return self

    def __exit__(self, *exc) -> None:
        self.revert()


def apply_inplace(
    weights: MutableMapping[str, torch.Tensor],
    spec: EditSpec,
    cache: VectorCache | None = None,
    component_map=None,
    strict: bool = False,
) -> InPlaceEdit:
    """Edit resident weights in place (tensors are written with copy_, so modules that own
    them see the edit). The resident weights are theta_goal (spec.goal is ignored); a
    base-anchored spec overwrites every key with theta_base + delta.

    An edit that makes a weight non-finite (NaN / inf in the resident dtype: a float32, bf16 or
    fp16 overflow) is reverted and refused with TvauditError before anything can use it. An edit
    that changes no weight warns (TvauditWarning), or with `strict` is reverted and raises; the
    returned edit's `delta_sq_norm` / `changed` say what it changed.
    """
    cache = cache or VectorCache()
    goal_view = DictSource(weights, name="<resident weights>")
    if spec.anchor_kind == "base":
        anchor = cache.source(spec.base)
        check_same_keys(anchor, weights.keys(), "base", "the resident weights")
        check_shapes(anchor, _InfoView(weights), "base", "the resident weights")
    else:
        anchor = _InfoView(weights)
    vectors = [cache.source(p) for p in spec.vector_paths()]
    plan = plan_edit(spec, anchor, vectors, component_map or _component_map(goal_view))
    touched = plan.keys if spec.anchor_kind == "base" else plan.selected
    originals: dict[str, torch.Tensor] = {}
    applied = AppliedDelta(norm=True)
    try:
        with torch.no_grad():
            for key in touched:
                w = weights[key]
                originals[key] = w.detach().clone()
                if spec.anchor_kind == "base":
                    base = anchor.get(key)
                    work = base.to(w.device, torch.float32 if w.is_floating_point() else w.dtype, copy=True)
                    edited = plan.add_to(key, work)
                    w.copy_(work)
                    ref = base.to(w.device, w.dtype) if edited else None  # theta_base as the resident dtype stores it
                elif w.dtype == torch.float32:
                    edited = plan.add_to(key, w.detach())  # fused, in place
                    ref = originals[key]
                else:
                    work = w.detach().float()
                    edited = plan.add_to(key, work)
                    if edited:
                        w.copy_(work)  # rounds to the resident dtype
                    ref = originals[key]
                if not edited and spec.anchor_kind != "base":
                    del originals[key]
                    continue
                if not all_finite(w):  # base-anchored: theta_base itself may not fit a narrower resident dtype
                    prior = originals[key] if spec.anchor_kind != "base" else anchor.get(key)
                    before = "" if all_finite(prior) else " (it held NaN / inf before the edit)"
                    raise TvauditError(f"<resident weights>: the edit makes tensor {key!r} non-finite in {w.dtype} "
                                       f"(NaN or inf){before}; lower alpha. The weights were restored")
                if edited:
                    applied.add(key, w, ref)
            _check_changed(applied, f"{spec.op} edit of the resident weights", strict)
    except BaseException:
        InPlaceEdit(weights, originals, plan).revert()
        raise
    return InPlaceEdit(weights, originals, plan, applied)


class _InfoView(TensorSource):
    """Shapes and dtypes of resident weights, for validation (no copies)."""

    def __init__(self, weights: MutableMapping[str, torch.Tensor]):
        self.path = Path("<resident weights>")
        self._w = weights

    def keys(self):
        return sorted(self._w)

    def info(self, key):
        t = self._w[key]
        return TensorInfo(tuple(t.shape), t.dtype)

    def get(self, key):
        return self._w[key].detach()

    def files(self):
        return []

    def __contains__(self, key):
        return key in self._w
