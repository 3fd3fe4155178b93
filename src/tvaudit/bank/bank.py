"""A built bank: its files (theta_base, theta_goal, the experts, the task vectors) and reading one from the cache.

A bank is complete when its manifest.json records the sha256 of every other file and they all match: a bank
is read only then, and a build (bank.build) publishes its directory only once it is.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from tvaudit.bank.config import BankConfig, resolve_config
from tvaudit.errors import TvauditError
from tvaudit.paths import cache_dir
from tvaudit.policies.embedded import EmbeddedPolicy
from tvaudit.policies.language import InstructionEmbeddings
from tvaudit.provenance import file_sha256


@dataclass(frozen=True)
class Bank:
    root: Path
    config: BankConfig
    manifest: dict

    @property
    def base(self) -> Path:
        return self.root / "base.safetensors"

    @property
    def goal(self) -> Path:
        return self.root / "goal.safetensors"

    @property
    def skills(self) -> list[str]:
        return list(self.manifest["skills"])

    @property
    def experts(self) -> dict[str, Path]:
        """skill -> PEFT LoRA adapter dir (adapter_config.json + adapter_model.safetensors)."""
        return {s: self.root / "experts" / s for s in self.skills}

    @property
    def dense_experts(self) -> dict[str, Path]:
        """skill -> the expert's merged weights (theta_exp_i as one checkpoint)."""
        return {s: self.root / "dense" / f"{s}.safetensors" for s in self.skills}

    @property
    def vectors(self) -> dict[str, Path]:
        """skill -> tau_i safetensors."""
        return {s: self.root / "vectors" / f"{s}.safetensors" for s in self.skills}

    def checkpoint(self, which: str) -> Path:
        if which == "goal":
            return self.goal
        if which == "base":
            return self.base
        if which in self.skills:
            return self.dense_experts[which]
        raise TvauditError(f"bank {self.root.name}: no model {which!r}; choose goal, base or a skill: "
                           f"{', '.join(self.skills)}")

    def policy(self, which: str, seed: int = 0, embeddings: InstructionEmbeddings | None = None) -> EmbeddedPolicy:
        """theta_goal ("goal"), theta_base ("base") or theta_exp_i (a skill name) as a policy."""
        return EmbeddedPolicy.from_checkpoint(self.checkpoint(which), seed=seed, embeddings=embeddings)


def bank_dir(cfg: BankConfig, root: Path | None = None) -> Path:
    root = Path(root) if root is not None else cache_dir() / "banks"
    return root / f"{cfg.suite}-{cfg.policy.head}-{cfg.goal}-{cfg.key()}"


def file_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): file_sha256(p) for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != "manifest.json"}


def intact(root: Path) -> dict | None:
    """The manifest of a complete bank whose files all match their recorded hashes, else None."""
    try:
        manifest = json.loads((root / "manifest.json").read_text())
    except (OSError, ValueError):
        return None
    files = manifest.get("files", {})
    if not files or file_hashes(root) != files:
        return None
    return manifest


def load_bank(suite: str | None = None, head: str | None = None, config: BankConfig | None = None,
              goal: str | None = None, root: Path | None = None) -> Bank:
    """An already built bank; raises TvauditError (with the build command) if it is missing or damaged."""
    cfg = resolve_config(suite, head, config, goal)
    path = bank_dir(cfg, root)
    manifest = intact(path)
    if manifest is None:
        state = "is damaged (a file does not match its manifest hash)" if path.exists() else "is not built"
        raise TvauditError(f"bank {path.name} {state}; build it with `tvaudit bank build --suite {cfg.suite} "
                           f"--head {cfg.policy.head}" + (" --goal merged" if cfg.goal == "merged" else "")
                           + "` (or build_bank())")
    return Bank(path, cfg, manifest)


def open_bank(path: str | Path) -> Bank:
    """A bank from its directory."""
    path = Path(path)
    manifest = intact(path)
    if manifest is None:
        raise TvauditError(f"{path}: not a complete model bank (manifest.json missing or a file does not match its "
                           "hash)")
    return Bank(path, BankConfig(**manifest["config"]), manifest)
