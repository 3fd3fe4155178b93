"""A tiny torch policy over LIBERO observations, and the small image sizes the LIBERO tests use."""

from __future__ import annotations

import numpy as np
import torch

from tvaudit.envs.libero import AGENTVIEW, PROPRIO, WRIST
from tvaudit.policies.base import EditablePolicy

IMAGE, RENDER = 32, 64  # small images keep the render cheap; the pipeline is the same at 224 / 256


class TinyLiberoPolicy(EditablePolicy):
    """Conv-free torch policy over LIBERO observations: pooled pixels + proprio -> a chunk of 7-d actions."""

    chunk_size = 4
    action_dim = 7

    def __init__(self, seed: int = 0, image_size: int = IMAGE):
        g = torch.Generator().manual_seed(seed)
        self.net = torch.nn.Linear(3 + 3 + 8, self.chunk_size * self.action_dim)
        with torch.no_grad():
            for p in self.net.parameters():
                p.copy_(0.3 * torch.randn(p.shape, generator=g))
        size = (image_size, image_size, 3)
        self.obs_spec = {AGENTVIEW: (size, "uint8"), WRIST: (size, "uint8"), PROPRIO: ((8,), "float32")}

    def predict(self, obs, instructions, slots=None):  # deterministic: slots change nothing
        pool = lambda x: torch.from_numpy(x).float().mean(dim=(1, 2)) / 255.0  # noqa: E731
        x = torch.cat([pool(obs[AGENTVIEW]), pool(obs[WRIST]), torch.from_numpy(obs[PROPRIO])], dim=1)
        with torch.no_grad():
            a = torch.tanh(self.net(x)).reshape(len(instructions), self.chunk_size, self.action_dim)
        return a.numpy().astype(np.float64)

    def weights(self):
        return dict(self.net.named_parameters())
