"""What removal baselines and diagnostics need from a policy's model, beyond rolling it out.

- `LossModel`: its trainable parameters, keyed like the checkpoint (so a trained copy is written
  with the weights layer and becomes an edit like any other), and a differentiable loss on a batch
  of demonstrations (behaviour cloning's, teacher-forced): NegGrad, GradDiff, relearning, the
  teacher-forced loss along an edit path and sampled sharpness use it.
- `HiddenStateModel`: hidden states per named layer on a batch of observations: the alignment score
  reads the final VLM state, CKA every layer.

A VLA of your own implements these two on its torch module (a few lines around its forward); the
embedded policy family does it in `EmbeddedModel`.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import torch


@dataclass(frozen=True)
class DemoBatch:
    """Demonstrations: observations with a leading batch axis, one instruction per row, and the
    demonstrator's action at each observation."""

    obs: Mapping[str, np.ndarray]
    instructions: Sequence[str]
    actions: np.ndarray  # [B, action_dim]

    def __len__(self) -> int:
        return len(self.instructions)

    def rows(self, index: np.ndarray | Sequence[int]) -> DemoBatch:
        index = np.asarray(index)
        return DemoBatch({k: v[index] for k, v in self.obs.items()}, [self.instructions[i] for i in index],
                         self.actions[index])


@runtime_checkable
class LossModel(Protocol):
    def named_parameters(self) -> Iterator[tuple[str, torch.nn.Parameter]]:
        """Trainable parameters, named like the checkpoint's keys."""

    def loss(self, batch: DemoBatch, generator: torch.Generator | None = None) -> torch.Tensor:
        """The scalar, differentiable imitation loss of the batch (noise, if any, from `generator`)."""


@runtime_checkable
class HiddenStateModel(Protocol):
    def hidden_layers(self) -> list[str]:
        """Names of the hidden states the model exposes, input side first."""

    def hidden_states(self, obs: Mapping[str, np.ndarray], instructions: Sequence[str],
                      layers: Sequence[str] | None = None) -> dict[str, torch.Tensor]:
        """layer -> [B, d] hidden state (all layers for None); an unknown name raises TvauditError."""
