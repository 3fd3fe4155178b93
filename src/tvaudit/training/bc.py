"""Behaviour cloning: minibatch training of an EmbeddedNet (or a PEFT wrapper of one).

A training set holds (skill id, state, expert action) rows and, per skill, the embeddings of its
instruction and paraphrases; each sampled row is paired with one of its skill's prompts drawn at
random, so the policy follows every phrasing. Sampling, flow noise and prompt choice all come
from one torch.Generator seeded explicitly, so a run is reproducible on CPU.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import nn


@dataclass
class TrainSet:
    prompts: torch.Tensor  # [n_skills, n_prompts, 384]
    skill_id: torch.Tensor  # [N] long
    state: torch.Tensor  # [N, 39]
    action: torch.Tensor  # [N, 4]

    @classmethod
    def build(cls, prompts: np.ndarray, parts: list[tuple[int, np.ndarray, np.ndarray]]) -> TrainSet:
        """parts: (skill id, states, actions) per chunk of data."""
        return cls(
            torch.from_numpy(np.asarray(prompts, np.float32)),
            torch.cat([torch.full((len(s),), i, dtype=torch.long) for i, s, _ in parts]),
            torch.from_numpy(np.concatenate([s for _, s, _ in parts]).astype(np.float32)),
            torch.from_numpy(np.concatenate([a for _, _, a in parts]).astype(np.float32)),
        )

    def __len__(self) -> int:
        return len(self.skill_id)

    def extend(self, skill_id: int, states: np.ndarray, actions: np.ndarray) -> None:
        self.skill_id = torch.cat([self.skill_id, torch.full((len(states),), skill_id, dtype=torch.long)])
        self.state = torch.cat([self.state, torch.from_numpy(np.asarray(states, np.float32))])
        self.action = torch.cat([self.action, torch.from_numpy(np.asarray(actions, np.float32))])


def lr_at(step: int, steps: int, lr: float, warmup: int = 50) -> float:
    """Linear warm-up, then cosine decay to 10% of lr."""
    if step < warmup:
        return lr * (step + 1) / warmup
    progress = (step - warmup) / max(1, steps - warmup)
    return lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * progress)))


Sampling = Literal["rows", "skills"]


def _row_sampler(data: TrainSet, sampling: Sampling, g: torch.Generator):
    """batch size -> row indices: uniform over rows, or over skills first and then over that skill's rows
    (so a skill with short episodes, or few DAgger failures, weighs as much as any other)."""
    if sampling == "rows":
        return lambda n: torch.randint(len(data), (n,), generator=g)
    order = torch.argsort(data.skill_id, stable=True)
    counts = torch.bincount(data.skill_id)
    present = torch.nonzero(counts).flatten()
    starts = torch.cumsum(counts, 0) - counts

    def sample(n: int) -> torch.Tensor:
        skill = present[torch.randint(len(present), (n,), generator=g)]
        offset = (torch.rand(n, generator=g) * counts[skill]).long().clamp_max(counts[skill] - 1)
        return order[starts[skill] + offset]

    return sample


def train(model: nn.Module, data: TrainSet, steps: int, lr: float, batch_size: int, seed: int,
          sampling: Sampling = "rows", log_every: int = 50) -> list[float]:
    """AdamW on the trainable parameters of `model`; returns the loss averaged per `log_every` steps."""
    params = [p for p in model.parameters() if p.requires_grad]
    # foreach: one kernel per op over all tensors, not a Python loop per tensor; on CPU the same floats (tested)
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.0, foreach=True)
    g = torch.Generator().manual_seed(seed)
    rows = _row_sampler(data, sampling, g)
    n_prompts = data.prompts.shape[1]
    model.train()
    curve, running = [], []
    for step in range(steps):
        for group in opt.param_groups:
            group["lr"] = lr_at(step, steps, lr)
        idx = rows(batch_size)
        sid = data.skill_id[idx]
        lang = data.prompts[sid, torch.randint(n_prompts, (batch_size,), generator=g)]
        loss = model(lang, data.state[idx], data.action[idx], generator=g)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        running.append(loss.item())
        if len(running) == log_every or step == steps - 1:
            curve.append(float(np.mean(running)))
            running = []
    model.eval()
    return curve
