"""Several tensor sources seen as one, each under a key prefix (a VLM plus separately saved heads)."""

from __future__ import annotations

from pathlib import Path

import torch

from tvaudit.errors import TvauditError
from tvaudit.weights.pt import PtFile
from tvaudit.weights.source import TensorInfo, TensorSource


class PrefixedSource(TensorSource):
    """Keys `<prefix><key>` of each part; at most one of the .pt parts is kept deserialized."""

    def __init__(self, parts: list[tuple[str, TensorSource]], path: str | Path, layout: str):
        self.path = Path(path)
        self.layout = layout
        self.parts = parts
        self._where: dict[str, tuple[TensorSource, str]] = {}
        for prefix, part in parts:
            for key in part.keys():
                full = prefix + key
                if full in self._where:
                    other = self._where[full][0].path
                    raise TvauditError(f"{self.path}: key {full!r} is defined twice, in {other} and in {part.path}")
                self._where[full] = (part, key)
        self._resident: PtFile | None = None

    def keys(self) -> list[str]:
        return sorted(self._where)

    def info(self, key: str) -> TensorInfo:
        if key not in self._where:
            raise self._missing(key)
        part, inner = self._where[key]
        return part.info(inner)

    def get(self, key: str) -> torch.Tensor:
        return self._part(key).get(self._where[key][1])

    def read_into(self, key: str, out: torch.Tensor) -> torch.Tensor:
        return self._part(key).read_into(self._where[key][1], out)

    def _part(self, key: str) -> TensorSource:
        if key not in self._where:
            raise self._missing(key)
        part = self._where[key][0]
        if isinstance(part, PtFile) and part is not self._resident:
            if self._resident is not None:
                self._resident.release()
            self._resident = part
        return part

    def files(self) -> list[Path]:
        return [f for _, part in self.parts for f in part.files()]

    def __contains__(self, key: str) -> bool:
        return key in self._where
