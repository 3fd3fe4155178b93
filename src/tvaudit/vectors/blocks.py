"""Block-wise streaming of one edited tensor: read, check, compute and write it in pieces.

A plain safetensors file is read straight into one reused block buffer (the format is
public: header, then raw little-endian bytes), so memory stays at a few blocks whatever
the tensor size; any other source (adapters, .pt files, shards) is read whole and cut
into views. Within a block, the arithmetic runs on sub-chunks below torch's parallel
grain size: memory-bound ops gain nothing from a second thread, and on a loaded machine
the thread hand-off costs more than the op.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch

from tvaudit.errors import TvauditError
from tvaudit.vectors.gram import sq_distance
from tvaudit.weights.source import SafetensorsFile, TensorSource, read_safetensors_header
from tvaudit.weights.validate import check_finite as _full_check_finite

BLOCK = 1 << 20  # elements per block read / written (4 MiB of float32)
SUB = 1 << 15  # elements per arithmetic sub-chunk (torch's grain size: one thread)


class BlockReader:
    """Flat blocks of a source's tensors; a block is valid until the next one is read."""

    def __init__(self, source: TensorSource, pool):
        self.source, self._pool = source, pool
        self._fh = None
        if isinstance(source, SafetensorsFile):
            header = read_safetensors_header(source.path)  # checked: not truncated or corrupt
            with open(source.path, "rb") as fh:
                self._data = 8 + int.from_bytes(fh.read(8), "little")
            self._offsets = {k: v["data_offsets"] for k, v in header.items() if k != "__metadata__"}
            self._fh = open(source.path, "rb", buffering=0)
            self._buf = torch.empty(BLOCK * 8, dtype=torch.uint8)

    def blocks(self, key: str) -> Iterator[torch.Tensor]:
        info = self.source.info(key)
        if self._fh is None:
            yield from tensor_blocks(self._pool.read(self.source, key))
            return
        start, end = self._offsets[key]
        esize = torch.empty((), dtype=info.dtype).element_size()
        pos, left = self._data + start, (end - start) // esize
        while left > 0:
            n = min(left, BLOCK)
            raw = self._buf[: n * esize]
            view, done = memoryview(raw.numpy()), 0
            while done < n * esize:
                self._fh.seek(pos + done)
                got = self._fh.readinto(view[done:])
                if not got:
                    raise TvauditError(f"{self.source.path}: file ended inside tensor {key!r}; re-download or rebuild it")
                done += got
            yield raw.view(info.dtype)
            pos, left = pos + n * esize, left - n

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()


def tensor_blocks(t: torch.Tensor) -> Iterator[torch.Tensor]:
    """Flat views of an in-memory tensor, BLOCK elements each."""
    flat = t.reshape(-1)
    for lo in range(0, flat.numel(), BLOCK):
        yield flat[lo : lo + BLOCK]


def all_finite(t: torch.Tensor) -> bool:
    """No NaN / inf. The sum is non-finite if any entry is (NaN and inf propagate), so one
    reduction decides the common case; only a non-finite sum (or one that overflowed) needs
    the elementwise test, which is ~10x slower."""
    if not t.is_floating_point() or not t.numel():
        return True
    return bool(torch.isfinite(t.sum())) or bool(torch.isfinite(t).all())


def check_finite(t: torch.Tensor, key: str, where: str) -> None:
    """Refuse NaN / inf, naming the key and file (the message comes from weights.validate)."""
    if not all_finite(t):
        _full_check_finite(t, key, where)


class AppliedDelta:
    """What an edit changed, both sides compared as the output stores them (so a delta that the
    cast to the output dtype rounds away counts as no change): the keys of the tensors that
    changed, and with `norm` also ||output - anchor||^2 in float64 (costs about as much as the
    edit's own arithmetic, so the streamed writer leaves it off)."""

    def __init__(self, norm: bool = False) -> None:
        self.norm = norm
        self.sq_norm = 0.0
        self.changed: set[str] = set()

    def add(self, key: str, out: torch.Tensor, anchor: torch.Tensor) -> None:
        if torch.equal(out, anchor):  # stops at the first difference: cheap unless nothing changed
            return
        self.changed.add(key)
        if self.norm:
            self.sq_norm += float(sq_distance(out, anchor))


def edited_blocks(anchor: BlockReader, key: str, terms: list[tuple[Iterator[torch.Tensor], float, TensorSource | None]],
                  dtype: torch.dtype, scratch: dict, applied: AppliedDelta | None = None) -> Iterator[torch.Tensor]:
    """anchor[key] + sum_j w_j * term_j, block by block, in `dtype`; terms are block iterators
    aligned with the anchor's. Each (cache-hot) result is checked after the cast to `dtype`:
    NaN / inf in any input reaches it, and so does an overflow of float32 or of a narrower
    output dtype; the culprit is looked up only on failure. `applied` accumulates the change."""
    for g in anchor.blocks(key):
        parts = [(next(it), w, src) for it, w, src in terms]
        if not parts and (g.dtype == dtype or not g.is_floating_point()):
            for lo in range(0, g.numel(), SUB):  # a copied tensor: only the check
                if not all_finite(g[lo : lo + SUB]):
                    _locate_non_finite(anchor.source, key, [], dtype)
            yield g
            continue
        in_place = g.dtype == torch.float32 == dtype
        n = g.numel()
        if in_place:
            out = g
        else:
            if dtype not in scratch:
                scratch[dtype] = torch.empty(BLOCK, dtype=dtype)
            out = scratch[dtype][:n]
        for lo in range(0, n, SUB):
            a = g[lo : lo + SUB]
            # the anchor as the output stores it; a copy where the sum below overwrites it
            ref = a.to(dtype, copy=in_place) if parts and applied is not None else None
            work = a.float()  # a view when float32: the block buffer is ours
            for t, w, _ in parts:
                work.add_(t[lo : lo + SUB].float(), alpha=w)
            if not in_place:
                out[lo : lo + SUB] = work
            if not all_finite(out[lo : lo + SUB]):
                _locate_non_finite(anchor.source, key, [src for _, _, src in parts], dtype)
            if ref is not None:
                applied.add(key, out[lo : lo + SUB], ref)
        yield out


def _locate_non_finite(anchor: TensorSource, key: str, sources: list[TensorSource | None], dtype: torch.dtype) -> None:
    check_finite(anchor.get(key), key, str(anchor.path))
    for src in sources:
        if src is not None:
            check_finite(src.get(key), key, str(src.path))
    wider = "" if dtype == torch.float32 else " or write a wider output dtype"
    raise TvauditError(f"{anchor.path}: the edit overflows {str(dtype).removeprefix('torch.')} in tensor {key!r}; "
                       f"lower alpha{wider}")
