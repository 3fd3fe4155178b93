"""The demonstration data every probe reads: a fixed, seeded sample of each skill's
demonstration observations, with the demonstrator's action at each (never the evaluation init
states: Meta-World's demonstrations start at init index 1000, disjoint from both splits).

A backend gives demonstrations by implementing `demonstrations(suite, skill) -> (DemoBatch,
provenance)`; Meta-World's come from its scripted experts (training.demos, cached).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from tvaudit.errors import TvauditError
from tvaudit.policies.models import DemoBatch
from tvaudit.provenance import hashed_seed


@runtime_checkable
class DemoSource(Protocol):
    def demonstrations(self, suite: str, skill: str) -> tuple[DemoBatch, dict[str, Any]]:
        """Every demonstration row of `skill` and where they came from (hashes, settings)."""


@dataclass(frozen=True)
class MetaWorldDemos:
    """Meta-World's scripted-expert demonstrations with a bank's settings (cached by training.demos)."""

    backend: Any
    episodes: int = 30
    sigma: float = 0.3
    seed: int = 0

    def demonstrations(self, suite: str, skill: str) -> tuple[DemoBatch, dict[str, Any]]:
        from tvaudit.training.demos import DEMO_INDEX_START, load_demos

        d = load_demos(self.backend, suite, skill, self.episodes, self.sigma, self.seed)
        instruction = self.backend.suite(suite).skill(skill).instruction
        batch = DemoBatch({"state": d.state}, [instruction] * len(d.state), d.action)
        return batch, {"source": "metaworld scripted expert", "sha256": d.sha256, "episodes": d.episodes,
                       "sigma": self.sigma, "seed": self.seed, "first_init_index": DEMO_INDEX_START}


def sample_seed(seed: int, skill: str) -> int:
    """The sampling stream of one skill: its name and the probe seed (not its position in a plan)."""
    return hashed_seed(f"{seed}:{skill}", bits=64)  # numpy's generators take all 64


def sample_rows(n_rows: int, size: int, seed: int, skill: str) -> np.ndarray:
    """`size` distinct row indices of `n_rows` (all of them if fewer), in increasing order."""
    if n_rows == 0:
        raise TvauditError(f"diagnostics: skill {skill!r} has no demonstration rows")
    rng = np.random.default_rng(sample_seed(seed, skill))
    return np.sort(rng.choice(n_rows, size=min(size, n_rows), replace=False))


@dataclass(frozen=True)
class Samples:
    """Per skill, the sampled demonstration rows (a DemoBatch) and a record of how they were drawn."""

    batches: Mapping[str, DemoBatch]
    record: Mapping[str, dict[str, Any]]

    def __getitem__(self, skill: str) -> DemoBatch:
        return self.batches[skill]

    def pooled(self, skills: Sequence[str]) -> DemoBatch:
        """The union of the skills' samples (theta_goal's minibatch: all skills)."""
        parts = [self.batches[s] for s in skills]
        obs = {k: np.concatenate([p.obs[k] for p in parts]) for k in parts[0].obs}
        return DemoBatch(obs, [t for p in parts for t in p.instructions], np.concatenate([p.actions for p in parts]))


def draw_samples(source: DemoSource, suite: str, skills: Sequence[str], size: int, seed: int) -> Samples:
    batches, record = {}, {}
    for skill in skills:
        batch, provenance = source.demonstrations(suite, skill)
        rows = sample_rows(len(batch), size, seed, skill)
        batches[skill] = batch.rows(rows)
        record[skill] = {**provenance, "rows_available": len(batch), "rows_sampled": len(rows), "sample_seed": seed,
                         "rows_sha256": hashlib.sha256(np.asarray(rows, np.int64).tobytes()).hexdigest()}
    return Samples(batches, record)
