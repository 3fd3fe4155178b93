"""Tiny torch policies with a declared observation spec (one deterministic, one drawing noise per
episode slot), and a reference editor, for the server tests."""

from __future__ import annotations

import time

import numpy as np
import torch

from tvaudit.policies.base import EditablePolicy


class TinyPolicy(EditablePolicy):
    """Linear map from (image, state, instruction length) to a 2-step chunk of 3-d actions."""

    chunk_size = 2
    action_dim = 3
    obs_spec = {"image": ((4, 4, 3), "uint8"), "state": ((5,), "float32")}

    def __init__(self, seed: int = 0, delay_s: float = 0.0):
        g = torch.Generator().manual_seed(seed)
        self.net = torch.nn.Linear(4 * 4 * 3 + 5 + 1, self.chunk_size * self.action_dim)
        with torch.no_grad():
            for p in self.net.parameters():
                p.copy_(torch.randn(p.shape, generator=g))
        self.delay_s = delay_s
        self.resets = []  # the seeds of every reset
        self.slots = []  # the slots of every predict

    def predict(self, obs, instructions, slots=None):
        self.slots.append(slots)
        return self.mean(obs, instructions)

    def mean(self, obs, instructions):
        time.sleep(self.delay_s)
        b = len(instructions)
        image = torch.from_numpy(obs["image"]).reshape(b, -1).float() / 255.0
        lengths = torch.tensor([[len(s) / 10.0] for s in instructions])
        x = torch.cat([image, torch.from_numpy(obs["state"]), lengths], dim=1)
        with torch.no_grad():
            return self.net(x).reshape(b, self.chunk_size, self.action_dim).numpy()

    def reset(self, seeds=None):
        self.resets.append(seeds)

    def weights(self):
        return dict(self.net.named_parameters())


class NoisyPolicy(TinyPolicy):
    """TinyPolicy plus Gaussian noise drawn, per row, from the stream of the row's episode slot (seeded by
    seeds[slot] of the last reset; without seeds, by the slot itself); rows run one at a time, so a row's
    numbers cannot depend on the rest of its batch."""

    stochastic = True

    def reset(self, seeds=None):
        super().reset(seeds)
        self.streams = {}

    def predict(self, obs, instructions, slots=None):
        self.slots.append(slots)
        seeds = self.resets[-1]
        out = []
        for row, slot in enumerate(range(len(instructions)) if slots is None else slots):
            if slot not in self.streams:
                self.streams[slot] = torch.Generator().manual_seed(slot if seeds is None else seeds[slot])
            mean = self.mean({k: v[row:row + 1] for k, v in obs.items()}, instructions[row:row + 1])
            out.append(mean + torch.randn(mean.shape, generator=self.streams[slot]).numpy())
        return np.concatenate(out)


class ShiftEdit:
    """Reference editor for the server tests: add `delta` to one tensor, restore the saved copy on revert."""

    def __init__(self, policy, spec):
        self.tensor = policy.weights()[spec["key"]]
        self.saved = self.tensor.detach().clone()
        with torch.no_grad():
            self.tensor.add_(float(spec["delta"]))

    def revert(self):
        with torch.no_grad():
            self.tensor.copy_(self.saved)


def make_obs(b: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "image": rng.integers(0, 256, size=(b, 4, 4, 3), dtype=np.uint8),
        "state": rng.standard_normal((b, 5)).astype(np.float32),
    }
