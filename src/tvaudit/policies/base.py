"""What the rollout engine needs from a policy.

A policy predicts an action chunk for a batch of observations (chunk length 1
for single-step policies). The lockstep runner keeps one queue of actions per
env and queries the policy only for the envs whose queue is empty, so
rendering and inference happen once per chunk.

An EditablePolicy also exposes its live weights under the checkpoint's key
names, so weights-layer edits apply in place and revert exactly.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import MutableMapping, Sequence

import numpy as np
import torch


class Policy(ABC):
    chunk_size: int = 1

    @abstractmethod
    def predict(self, obs: dict[str, np.ndarray], instructions: Sequence[str]) -> np.ndarray:
        """obs: arrays with a leading batch axis B; returns actions [B, chunk, action_dim]."""

    def reset(self) -> None:
        """Forget per-episode state (called before a batch of episodes)."""

    def close(self) -> None:
        """Release what the policy holds outside this process (a served policy: its server claim)."""


class EditablePolicy(Policy):
    @abstractmethod
    def weights(self) -> MutableMapping[str, torch.Tensor]:
        """Live parameter tensors keyed like the policy's checkpoint (edits write into them)."""
