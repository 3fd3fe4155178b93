"""What the rollout engine needs from a policy.

A policy predicts an action chunk for a batch of observations (chunk length 1
for single-step policies). The lockstep runner keeps one queue of actions per
env and queries the policy only for the envs whose queue is empty, so
rendering and inference happen once per chunk.

Episodes and seeds. Before a lockstep batch the runner calls `reset(seeds)`
with one seed per env of the batch (its "slot"); every `predict` then names
the slot of each of its rows. A stochastic policy (a flow-matching or
diffusion head, a sampling decoder) draws the noise of slot s from a stream
seeded by seeds[s] alone, so an episode's actions do not depend on which other
episodes shared its batch, or on when it was queried. A deterministic policy
ignores both; it declares `stochastic = False`, and an audit refuses to count
several seeds of an episode whose policy and env are both deterministic
(they would be repeats, not new trials).

An EditablePolicy also exposes its live weights under the checkpoint's key
names, so weights-layer edits apply in place and revert exactly.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, MutableMapping, Sequence

import numpy as np
import torch


class Policy(ABC):
    chunk_size: int = 1
    stochastic: bool = False  # True: actions depend on the episode seed (sampled noise)
    # What the policy reads: observation key -> (shape without the batch axis, dtype name); None: undeclared.
    obs_spec: Mapping[str, tuple[tuple[int, ...], str]] | None = None
    action_dim: int | None = None

    @abstractmethod
    def predict(self, obs: dict[str, np.ndarray], instructions: Sequence[str],
                slots: Sequence[int] | None = None) -> np.ndarray:
        """obs: arrays with a leading batch axis B; slots: the env slot (index into the last
        reset's seeds) of each row, None meaning rows 0..B-1; returns actions [B, chunk, action_dim]."""

    def reset(self, seeds: Sequence[int] | None = None) -> None:
        """Start a batch of episodes: forget per-episode state; slot s's noise comes from seeds[s]."""

    def close(self) -> None:
        """Release what the policy holds outside this process (a served policy: its server claim)."""


class EditablePolicy(Policy):
    @abstractmethod
    def weights(self) -> MutableMapping[str, torch.Tensor]:
        """Live parameter tensors keyed like the policy's checkpoint (edits write into them)."""
