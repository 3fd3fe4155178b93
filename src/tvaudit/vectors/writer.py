"""Streaming, atomic safetensors writer and the manifest written next to every output.

The header is computed up front from (key, shape, dtype), then tensor bytes are
written one tensor at a time, so peak memory is about one tensor whatever the
model size. Bytes go to a temp file in the output directory, which is fsynced
and renamed over the destination only when every tensor was written: a failed
edit leaves no partial file behind.
"""

from __future__ import annotations

import datetime as _dt
import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from tvaudit.errors import TvauditError
from tvaudit.files import atomic_open, check_output, write_json
from tvaudit.provenance import cached_file_sha256, package_versions
from tvaudit.weights.source import _ST_DTYPES

_DTYPE_CODES = {v: k for k, v in _ST_DTYPES.items()}


def manifest_path(out: Path) -> Path:
    """OUT.safetensors -> OUT.manifest.json (same directory); any other name gets `.manifest.json`
    appended, so `neg_a1.5` and `neg_a1.25` do not both map to `neg_a1.manifest.json`."""
    out = Path(out)
    if out.suffix == ".safetensors":
        return out.with_name(out.stem + ".manifest.json")
    return out.with_name(out.name + ".manifest.json")


def check_writable(out: Path, force: bool, inputs: Iterable[Path] = ()) -> None:
    """Refuse, before anything is written, an output (or its manifest) that is a directory, one of
    the `inputs` files, existing without force, or in a missing or unwritable directory."""
    inputs = list(inputs)
    for p in (out, manifest_path(out)):
        check_output(p, force=force, inputs=inputs)


@dataclass(frozen=True)
class _Entry:
    key: str
    shape: tuple[int, ...]
    dtype: torch.dtype
    start: int
    end: int


class StreamingSafetensorsWriter:
    """Write tensors in a declared order into OUT atomically.

    Use as a context manager: `write(key, tensor)` once per declared entry, in
    order; on a clean exit the file is fsynced and renamed into place, on an
    exception the temp file is removed and OUT is untouched. The header is
    canonical (entries in declared order, metadata sorted by key), so the same
    tensors and metadata always give the same bytes; the safetensors library's
    own writer orders the metadata at random (safetensors issue #584), which
    would give a rebuilt, bitwise-identical checkpoint another file hash.
    """

    def __init__(
        self,
        out: str | Path,
        entries: list[tuple[str, tuple[int, ...], torch.dtype]],
        metadata: dict[str, str] | None = None,
        force: bool = False,
    ):
        self.out = Path(out)
        check_writable(self.out, force)
        self._entries: list[_Entry] = []
        offset = 0
        header: dict[str, Any] = {}
        if metadata:
            header["__metadata__"] = {str(k): str(v) for k, v in sorted(metadata.items())}
        for key, shape, dtype in entries:
            if dtype not in _DTYPE_CODES:
                raise TvauditError(f"{self.out}: cannot store {key!r} with dtype {dtype} in safetensors")
            nbytes = _numel(shape) * torch.empty((), dtype=dtype).element_size()
            self._entries.append(_Entry(key, tuple(shape), dtype, offset, offset + nbytes))
            header[key] = {"dtype": _DTYPE_CODES[dtype], "shape": list(shape), "data_offsets": [offset, offset + nbytes]}
            offset += nbytes
        raw = json.dumps(header, separators=(",", ":")).encode()
        raw += b" " * (-len(raw) % 8)  # the safetensors library aligns the data start to 8 bytes
        self._header = len(raw).to_bytes(8, "little") + raw
        self._next = 0
        self._file = atomic_open(self.out)
        self._fh = None

    def __enter__(self) -> StreamingSafetensorsWriter:
        self._fh = self._file.__enter__()
        self._fh.write(self._header)
        return self

    def write(self, key: str, tensor: torch.Tensor) -> None:
        """The next declared tensor, whole."""
        e = self._expect(key)
        if tuple(tensor.shape) != e.shape:
            raise TvauditError(f"{self.out}: {key!r} declared with shape {e.shape}, got {tuple(tensor.shape)}")
        self.write_parts(key, [tensor])

    def write_parts(self, key: str, parts) -> None:
        """The next declared tensor as consecutive flat chunks (any split), so a caller can
        compute and write it piece by piece."""
        e = self._expect(key)
        written = 0
        for part in parts:
            if part.dtype != e.dtype:
                raise TvauditError(f"{self.out}: {key!r} declared as {e.dtype}, got a {part.dtype} chunk")
            t = part.detach().to("cpu").contiguous()
            if t.numel():
                # a uint8 view exposes the raw bytes of any dtype (bf16 included) without a copy
                raw = t.reshape(-1).view(torch.uint8).numpy()
                written += raw.nbytes
                if written > e.end - e.start:
                    break
                self._fh.write(raw.data)
        if written != e.end - e.start:
            raise TvauditError(f"{self.out}: {key!r} needs {e.end - e.start} bytes, got {written}")
        self._next += 1

    def _expect(self, key: str) -> _Entry:
        if self._next >= len(self._entries):
            raise TvauditError(f"{self.out}: tensor {key!r} was not declared in the header")
        e = self._entries[self._next]
        if key != e.key:
            raise TvauditError(f"{self.out}: expected {e.key!r} next, got {key!r}")
        return e

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None and self._next != len(self._entries):
            missing = [e.key for e in self._entries[self._next :]]
            error = TvauditError(f"{self.out}: {len(missing)} declared tensors never written (first: {missing[:3]})")
            self._file.__exit__(TvauditError, error, None)  # removes the temporary
            raise error
        self._file.__exit__(exc_type, exc, tb)  # renamed into place on success, removed on an exception


def write_tensors(out: str | Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None,
                  force: bool = False) -> Path:
    """`tensors` (in their dict order) into OUT with a canonical header, atomically."""
    entries = [(k, tuple(t.shape), t.dtype) for k, t in tensors.items()]
    with StreamingSafetensorsWriter(out, entries, metadata=metadata, force=force) as w:
        for k, t in tensors.items():
            w.write(k, t)
    return Path(out)


def write_manifest(out: Path, manifest: dict[str, Any]) -> None:
    """OUT.manifest.json next to OUT, written atomically."""
    write_json(manifest_path(out), manifest, indent=2, sort_keys=True)


def file_hashes(sources: Iterable) -> dict[str, str]:
    """sha256 of every file the given tensor sources read, keyed by path (remembered across edits)."""
    out: dict[str, str] = {}
    for src in sources:
        for f in src.files():
            if str(f) not in out:
                out[str(f)] = cached_file_sha256(f)
    return out


def build_manifest(operator: str, inputs: dict[str, str], params: dict[str, Any]) -> dict[str, Any]:
    """What produced an output: input hashes, operator and its parameters, package versions, time."""
    return {
        "operator": operator,
        "inputs_sha256": inputs,
        "params": params,
        "versions": package_versions(),
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }


def _numel(shape: tuple[int, ...]) -> int:
    n = 1
    for s in shape:
        n *= int(s)
    return n
