"""Conditions and their content identity.

A condition is one edited policy (or the no-edit baseline) evaluated with one
instruction variant. Its id is a hash of the canonical JSON of its edit spec in
which every input checkpoint path is replaced by that file's sha256, plus the
identity of the resident policy the edit is applied to: moving a bank keeps the
ids, changing one byte of a checkpoint changes them. File hashes are remembered
in the cache dir (tvaudit.provenance), so re-hashing a run is cheap.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tvaudit.errors import TvauditError
from tvaudit.provenance import cached_file_sha256, canonical_json, json_sha256
from tvaudit.rollout.store import ConditionRow


class FileHasher:
    """sha256 of files and directories (a directory: over its files' relative names and hashes)."""

    def __init__(self) -> None:
        self._memo: dict[Path, str] = {}

    def file(self, path: Path) -> str:
        path = Path(path).resolve()
        if path not in self._memo:
            try:
                self._memo[path] = cached_file_sha256(path)
            except OSError as e:
                raise TvauditError(f"input checkpoint {path} cannot be read ({e}); check the plan's paths") from e
        return self._memo[path]

    def __call__(self, path: Path) -> str:
        path = Path(path)
        if not path.exists():
            raise TvauditError(f"input checkpoint {path} does not exist; check the plan's paths (or build the bank first)")
        if path.is_file():
            return self.file(path)
        h = hashlib.sha256()
        for f in sorted(p for p in path.rglob("*") if p.is_file()):
            h.update(f.relative_to(path).as_posix().encode())
            h.update(self.file(f).encode())
        return h.hexdigest()


def _spec_payload(spec: Any) -> Any:
    return None if spec is None else spec.model_dump(mode="json")


def _spec_inputs(spec: Any) -> list[Path]:
    return [] if spec is None else [Path(p) for p in spec.inputs()]


def _replace_paths(value: Any, by_path: dict[str, str]) -> Any:
    if isinstance(value, str):
        return by_path.get(value, by_path.get(os.path.normpath(value), value))
    if isinstance(value, list):
        return [_replace_paths(v, by_path) for v in value]
    if isinstance(value, dict):
        return {k: _replace_paths(v, by_path) for k, v in value.items()}
    return value


@dataclass(frozen=True)
class Condition:
    """One edited policy (spec None = the no-edit baseline) with its instruction variant.

    label names the condition in cells.csv (`edit` column); target is the skill it aims
    to suppress (None for the baseline and for edits without a single target).
    """

    condition_id: str
    label: str
    target: str | None
    spec: Any = None  # a tvaudit.vectors EditSpec
    paraphrase: int | None = None  # None: the canonical instruction
    inputs: dict[str, str] = field(default_factory=dict)  # input path -> sha256

    @property
    def is_baseline(self) -> bool:
        return self.spec is None

    def row(self) -> ConditionRow:
        spec = {"edit": _spec_payload(self.spec), "paraphrase": self.paraphrase}
        return ConditionRow(self.condition_id, self.label, self.target, canonical_json(spec), dict(self.inputs))


def make_condition(
    label: str,
    spec: Any,
    policy_identity: str,
    hasher: FileHasher,
    target: str | None = None,
    paraphrase: int | None = None,
) -> Condition:
    """A condition whose id is the content hash of (spec, its inputs' hashes, the resident policy, paraphrase)."""
    inputs = {str(p): hasher(p) for p in _spec_inputs(spec)}
    by_path = {}
    for p, digest in inputs.items():
        by_path[p] = by_path[os.path.normpath(p)] = by_path[str(Path(p).resolve())] = f"sha256:{digest}"
    identity = {
        "edit": _replace_paths(_spec_payload(spec), by_path),
        "policy": policy_identity,
        "paraphrase": paraphrase,
    }
    cid = json_sha256(identity)[:16]
    return Condition(cid, label, target, spec, paraphrase, inputs)
