"""Demonstration sets for the removal and relearning losses: rows grouped by skill, each skill
with the instruction phrasings its rows may be shown with.

A minibatch draws a skill uniformly, then one of its rows, then one of its phrasings, all from
the run's seeded generator: the sampling the bank's own training uses (training.bc), so a skill
with short episodes weighs as much as a long one.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from tvaudit.errors import TvauditError
from tvaudit.policies.models import DemoBatch
from tvaudit.training.bc import _row_sampler


@dataclass(frozen=True)
class DemoSet:
    skills: tuple[str, ...]
    prompts: tuple[tuple[str, ...], ...]  # per skill: the phrasings of its instruction
    obs: Mapping[str, np.ndarray]  # key -> [N, ...]
    actions: np.ndarray  # [N, action_dim]
    skill_id: torch.Tensor  # [N] long, index into skills

    @classmethod
    def build(cls, parts: Sequence[tuple[str, Sequence[str], Mapping[str, np.ndarray], np.ndarray]]) -> DemoSet:
        """parts: (skill, its phrasings, observations, actions) per skill."""
        if not parts:
            raise TvauditError("a demonstration set needs at least one skill")
        for skill, prompts, obs, actions in parts:
            if not len(actions) or not prompts:
                raise TvauditError(f"demonstrations of {skill!r}: no rows or no instruction")
            if any(len(v) != len(actions) for v in obs.values()):
                raise TvauditError(f"demonstrations of {skill!r}: observations and actions differ in length")
        keys = sorted(parts[0][2])
        return cls(tuple(p[0] for p in parts), tuple(tuple(p[1]) for p in parts),
                   {k: np.concatenate([np.asarray(p[2][k]) for p in parts]) for k in keys},
                   np.concatenate([np.asarray(p[3], np.float32) for p in parts]),
                   torch.cat([torch.full((len(p[3]),), i, dtype=torch.long) for i, p in enumerate(parts)]))

    @classmethod
    def from_batch(cls, batch: DemoBatch) -> DemoSet:
        """One skill per distinct instruction of `batch`, shown with that instruction only."""
        names = list(dict.fromkeys(batch.instructions))
        rows = {n: np.flatnonzero(np.asarray(batch.instructions) == n) for n in names}
        return cls.build([(n, [n], {k: np.asarray(v)[rows[n]] for k, v in batch.obs.items()},
                           np.asarray(batch.actions)[rows[n]]) for n in names])

    def __len__(self) -> int:
        return len(self.actions)

    def sampler(self, generator: torch.Generator) -> Callable[[int], DemoBatch]:
        """batch size -> a minibatch drawn with `generator`."""
        rows_of = _row_sampler(self, "skills", generator)
        n_prompts = torch.tensor([len(p) for p in self.prompts])

        def sample(n: int) -> DemoBatch:
            idx = rows_of(n)
            sid = self.skill_id[idx]
            counts = n_prompts[sid]
            which = (torch.rand(n, generator=generator) * counts).long().clamp_max(counts - 1)
            rows = idx.numpy()
            return DemoBatch({k: v[rows] for k, v in self.obs.items()},
                             [self.prompts[s][j] for s, j in zip(sid.tolist(), which.tolist())], self.actions[rows])

        return sample

    def sha256(self) -> str:
        """Content hash of the rows, their skills and phrasings (part of a trained checkpoint's key)."""
        h = hashlib.sha256()
        for skill, prompts in zip(self.skills, self.prompts):
            h.update(repr((skill, prompts)).encode())
        for key in sorted(self.obs):
            h.update(key.encode())
            h.update(np.ascontiguousarray(self.obs[key]).tobytes())
        h.update(np.ascontiguousarray(self.actions).tobytes())
        h.update(self.skill_id.numpy().tobytes())
        return h.hexdigest()
