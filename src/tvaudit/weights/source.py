"""The tensor-source interface and the safetensors readers (single file, sharded dir).

A TensorSource maps checkpoint keys to tensors and loads one tensor at a time,
so nothing ever holds a whole model. Every reader (PEFT adapters, MergeVLA /
OpenVLA-OFT dirs, LeRobot dirs) implements this interface.
"""

from __future__ import annotations

import hashlib
import json
import struct
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path

import torch

from tvaudit.errors import TvauditError
from tvaudit.provenance import hash_file_into

_ST_DTYPES = {
    "F64": torch.float64, "F32": torch.float32, "F16": torch.float16, "BF16": torch.bfloat16,
    "I64": torch.int64, "I32": torch.int32, "I16": torch.int16, "I8": torch.int8,
    "U8": torch.uint8, "BOOL": torch.bool,
    "U16": torch.uint16, "U32": torch.uint32, "U64": torch.uint64,
    "F8_E4M3": torch.float8_e4m3fn, "F8_E5M2": torch.float8_e5m2,
}


@dataclass(frozen=True)
class TensorInfo:
    shape: tuple[int, ...]
    dtype: torch.dtype


class TensorSource(ABC):
    """A read-only mapping key -> tensor, loaded lazily one tensor at a time.

    `layout` names the on-disk layout ("safetensors", "sharded", "lerobot",
    "mergevla", "peft", "pt", "memory", "tau"); it picks the built-in component map.
    """

    path: Path
    layout: str = "memory"

    @abstractmethod
    def keys(self) -> list[str]:
        """All keys, sorted."""

    @abstractmethod
    def info(self, key: str) -> TensorInfo:
        """Shape and dtype without reading the data."""

    @abstractmethod
    def get(self, key: str) -> torch.Tensor:
        """Load one tensor (a fresh CPU tensor the caller may modify)."""

    @abstractmethod
    def files(self) -> list[Path]:
        """The files whose bytes define this source (for content hashes)."""

    def __contains__(self, key: str) -> bool:
        return key in set(self.keys())

    def read_into(self, key: str, out: torch.Tensor) -> torch.Tensor:
        """Load tensor `key` into `out` (contiguous, same shape and dtype) and return it.

        Loops that process many tensors can reuse one buffer instead of faulting in
        fresh memory per tensor; readers that can, read straight into it.
        """
        _check_out(self.path, key, self.info(key), out)
        return out.copy_(self.get(key))

    def sha256(self) -> str:
        """Content hash over the backing files, in a stable order."""
        h = hashlib.sha256()
        for f in sorted(self.files()):
            h.update(f.name.encode())
            hash_file_into(h, f)
        return h.hexdigest()

    def _missing(self, key: str) -> TvauditError:
        return TvauditError(f"{self.path}: no tensor named {key!r}")


def _check_out(path: Path, key: str, info: TensorInfo, out: torch.Tensor) -> None:
    if tuple(out.shape) != tuple(info.shape) or out.dtype != info.dtype or not out.is_contiguous():
        raise TvauditError(
            f"{path}: read_into({key!r}) needs a contiguous {info.dtype} tensor of shape {info.shape}, "
            f"got {out.dtype} {tuple(out.shape)}{'' if out.is_contiguous() else ' (not contiguous)'}"
        )


def read_safetensors_header(path: Path) -> dict:
    """Parse and check a safetensors header; a truncated or corrupt file raises TvauditError."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            raw = fh.read(8)
            if len(raw) < 8:
                raise TvauditError(f"{path}: corrupt safetensors file (shorter than its 8-byte header length)")
            (n,) = struct.unpack("<Q", raw)
            if n > size - 8:
                raise TvauditError(f"{path}: corrupt safetensors file (header length {n} exceeds file size {size})")
            header = json.loads(fh.read(n))
    except (OSError, ValueError) as e:
        raise TvauditError(f"{path}: cannot read safetensors header: {e}") from e
    end = max((v["data_offsets"][1] for k, v in header.items() if k != "__metadata__"), default=0)
    if 8 + n + end > size:
        raise TvauditError(
            f"{path}: truncated safetensors file ({size} bytes, tensors need {8 + n + end}); re-download or rebuild it"
        )
    return header


class SingleFileSource(TensorSource):
    """A source backed by one file whose shapes and dtypes are read up front into self._info."""

    _info: dict[str, TensorInfo]

    def keys(self) -> list[str]:
        return sorted(self._info)

    def info(self, key: str) -> TensorInfo:
        try:
            return self._info[key]
        except KeyError:
            raise self._missing(key) from None

    def files(self) -> list[Path]:
        return [self.path]

    def __contains__(self, key: str) -> bool:
        return key in self._info


class SafetensorsFile(SingleFileSource):
    """One .safetensors file.

    get() reads the tensor's bytes straight into a fresh tensor (offsets from the
    header) instead of through safetensors' memory map: the map would make every
    tensor ever read count in the resident set, and the same handle hands out the
    same memory twice, so a caller modifying one tensor would change the next read.
    """

    layout = "safetensors"

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise TvauditError(f"{self.path}: no such safetensors file")
        header = read_safetensors_header(self.path)
        self.metadata: dict[str, str] = header.pop("__metadata__", {}) or {}
        try:
            self._info = {
                k: TensorInfo(tuple(v["shape"]), _ST_DTYPES[v["dtype"]]) for k, v in header.items()
            }
        except KeyError as e:
            raise TvauditError(f"{self.path}: unsupported tensor dtype {e}") from e
        with open(self.path, "rb") as fh:
            self._data_start = 8 + struct.unpack("<Q", fh.read(8))[0]
        self._offsets = {k: tuple(v["data_offsets"]) for k, v in header.items()}

    def get(self, key: str) -> torch.Tensor:
        info = self.info(key)
        return self.read_into(key, torch.empty(info.shape, dtype=info.dtype))

    def read_into(self, key: str, out: torch.Tensor) -> torch.Tensor:
        info = self.info(key)
        _check_out(self.path, key, info, out)
        start, end = self._offsets[key]
        if out.numel() == 0:
            return out
        buf = out.reshape(-1).view(torch.uint8).numpy()
        if buf.nbytes != end - start:
            raise TvauditError(
                f"{self.path}: corrupt safetensors header: {key!r} has {end - start} bytes for shape {info.shape}"
            )
        view, done = memoryview(buf).cast("B"), 0
        # Unbuffered reads land directly in the tensor; one read() returns at most ~2 GiB, so loop.
        with open(self.path, "rb", buffering=0) as fh:
            fh.seek(self._data_start + start)
            while done < len(view):
                n = fh.readinto(view[done:])
                if not n:
                    raise TvauditError(f"{self.path}: truncated while reading {key!r}; re-download or rebuild it")
                done += n
        return out


class ShardedSafetensors(TensorSource):
    """A Hugging Face sharded dir: model.safetensors.index.json + shards."""

    INDEX = "model.safetensors.index.json"
    layout = "sharded"

    def __init__(self, path: str | Path, index_name: str = INDEX):
        self.path = Path(path)
        index_path = self.path / index_name
        try:
            weight_map: dict[str, str] = json.loads(index_path.read_text())["weight_map"]
        except (OSError, ValueError, KeyError) as e:
            raise TvauditError(f"{index_path}: not a readable sharded-checkpoint index ({e})") from e
        self._shards = {name: SafetensorsFile(self.path / name) for name in sorted(set(weight_map.values()))}
        self._index_name = index_name
        self._where = {}
        for key, shard in weight_map.items():
            if key not in self._shards[shard]:
                raise TvauditError(f"{index_path}: index puts {key!r} in {shard}, which does not hold it")
            self._where[key] = self._shards[shard]

    def keys(self) -> list[str]:
        return sorted(self._where)

    def info(self, key: str) -> TensorInfo:
        if key not in self._where:
            raise self._missing(key)
        return self._where[key].info(key)

    def get(self, key: str) -> torch.Tensor:
        if key not in self._where:
            raise self._missing(key)
        return self._where[key].get(key)

    def read_into(self, key: str, out: torch.Tensor) -> torch.Tensor:
        if key not in self._where:
            raise self._missing(key)
        return self._where[key].read_into(key, out)

    def files(self) -> list[Path]:
        return [self.path / self._index_name, *(s.path for s in self._shards.values())]

    def __contains__(self, key: str) -> bool:
        return key in self._where


class DictSource(TensorSource):
    """In-memory tensors behind the same interface (test fixtures, resident policies)."""

    def __init__(self, tensors: dict[str, torch.Tensor], name: str = "<memory>", layout: str = "memory"):
        self.path = Path(name)
        self.layout = layout
        self._t = tensors

    def keys(self) -> list[str]:
        return sorted(self._t)

    def info(self, key: str) -> TensorInfo:
        if key not in self._t:
            raise self._missing(key)
        t = self._t[key]
        return TensorInfo(tuple(t.shape), t.dtype)

    def get(self, key: str) -> torch.Tensor:
        if key not in self._t:
            raise self._missing(key)
        return self._t[key].clone()

    def files(self) -> list[Path]:
        return []

    def sha256(self) -> str:
        h = hashlib.sha256()
        for k in self.keys():
            t = self._t[k].contiguous()
            h.update(k.encode())
            h.update(str(t.dtype).encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
        return h.hexdigest()

    def __contains__(self, key: str) -> bool:
        return key in self._t
