"""A two-skill toy model for the probes: h = x W^T (one linear layer "lin", the hidden state of
both layers "in" = x and "lin"), loss = mean |x W^T - a|; its task vectors are written as files."""

from __future__ import annotations

import numpy as np
import torch
from safetensors.torch import save_file

from tvaudit.errors import TvauditError
from tvaudit.policies.models import DemoBatch

W0 = [[1.0, 0.0], [0.0, 1.0]]
TAU_A = [[1.0, 0.5], [0.0, 0.0]]  # moves skill A's inputs (x0) most, B's (x1) by its 0.5 leak
TAU_B = [[0.0, 0.0], [0.2, 1.0]]


class ToyModel:
    def __init__(self, w=W0):
        self.w = torch.nn.Parameter(torch.tensor(w, dtype=torch.float32), requires_grad=False)

    def weights(self):
        return {"lin.weight": self.w.data}

    def named_parameters(self):
        yield "lin.weight", self.w

    def hidden_layers(self):
        return ["in", "lin"]

    def hidden_states(self, obs, instructions, layers=None):
        if any(name not in self.hidden_layers() for name in layers or ()):
            raise TvauditError("toy: no such layer")
        x = torch.as_tensor(np.asarray(obs["state"], dtype=np.float32))
        hidden = {"in": x, "lin": x @ self.w.T}
        return {name: hidden[name] for name in (layers or self.hidden_layers())}

    def loss(self, batch, generator=None):
        x = torch.as_tensor(np.asarray(batch.obs["state"], dtype=np.float32))
        return (x @ self.w.T - torch.as_tensor(batch.actions)).abs().mean()


def batch(rows, actions=None) -> DemoBatch:
    rows = np.asarray(rows, dtype=np.float32)
    actions = np.zeros_like(rows) if actions is None else np.asarray(actions, dtype=np.float32)
    return DemoBatch({"state": rows}, ["toy"] * len(rows), actions)


DATA = {"A": batch([[1.0, 0.0], [2.0, 0.0]], [[1.5, 0.1], [1.0, -0.2]]), "B": batch([[0.0, 1.0]], [[0.3, 0.5]])}


def write_vectors(tmp_path) -> dict[str, str]:
    out = {}
    for name, tau in (("A", TAU_A), ("B", TAU_B)):
        out[name] = str(tmp_path / f"tau_{name}.safetensors")
        save_file({"lin.weight": torch.tensor(tau, dtype=torch.float32)}, out[name])
    return out
