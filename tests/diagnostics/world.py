"""The point-mass test world with what the diagnostics need: a policy whose model() gives hidden
states and a teacher-forced loss over its live gains, and a backend with demonstrations.

Hidden layers of an observation of skill k at state (x, g):
    embed = gain[k] * onehot(k)          (4-d)
    out   = embed * tanh(4 (g - x))      (4-d)
so under gain -> gain - eps * tau_i the embed state of skill k moves by eps * |tau_i[k]|, and
AS_i at `embed` is |tau_i[i]| / mean_{k != i} |tau_i[k]| by hand. The loss is the L1 distance of
the action gain[k] * tanh(4 (g - x)) to the demonstrator's tanh(4 (g - x)) (gain 1).
"""

from __future__ import annotations

import numpy as np
import torch
from rollout.pointmass import DT, TOL, GainPolicy, PointMassBackend, goal

from tvaudit.errors import TvauditError
from tvaudit.policies.models import DemoBatch
from tvaudit.rollout.runtime import Runtime


def skill_index(instructions) -> torch.Tensor:
    return torch.tensor([int(s.split()[-1]) for s in instructions])


class GainModel:
    def __init__(self, policy: GainPolicy):
        self.policy = policy

    def named_parameters(self):
        yield "head.gain", self.policy.gain

    def hidden_layers(self) -> list[str]:
        return ["embed", "out"]

    def hidden_states(self, obs, instructions, layers=None):
        unknown = [name for name in layers or () if name not in self.hidden_layers()]
        if unknown:
            raise TvauditError(f"gain model: no hidden layer {unknown[0]!r}")
        state = torch.as_tensor(np.asarray(obs["state"], dtype=np.float32))
        k = skill_index(instructions)
        embed = torch.nn.functional.one_hot(k, len(self.policy.gain)).float() * self.policy.gain[k][:, None]
        hidden = {"embed": embed, "out": embed * torch.tanh(4.0 * (state[:, 1] - state[:, 0]))[:, None]}
        return {name: hidden[name] for name in (layers or self.hidden_layers())}

    def loss(self, batch: DemoBatch, generator=None) -> torch.Tensor:
        state = torch.as_tensor(np.asarray(batch.obs["state"], dtype=np.float32))
        k = skill_index(batch.instructions)
        action = self.policy.gain[k] * torch.tanh(4.0 * (state[:, 1] - state[:, 0]))
        return (action - torch.as_tensor(batch.actions[:, 0])).abs().mean()


class ModelGainPolicy(GainPolicy):
    def model(self) -> GainModel:
        return GainModel(self)


def expert_demo(k: int, init_index: int, steps: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """The gain-1 expert's states [x, g] and actions along one episode from x = 0."""
    g, x = goal(k, init_index), 0.0
    states, actions = [], []
    for _ in range(steps):
        a = float(np.tanh(4.0 * (g - x)))
        states.append([x, g])
        actions.append([a])
        x += DT * a
        if abs(x - g) < TOL:
            break
    return np.asarray(states, np.float32), np.asarray(actions, np.float32)


class DemoBackend(PointMassBackend):
    def demonstrations(self, suite: str, skill: str):
        k = self.suite(suite).names.index(skill)
        parts = [expert_demo(k, 1000 + i) for i in range(3)]
        states = np.concatenate([p[0] for p in parts])
        actions = np.concatenate([p[1] for p in parts])
        instruction = self.suite(suite).skill(skill).instruction
        return DemoBatch({"state": states}, [instruction] * len(states), actions), {"source": "gain-1 expert",
                                                                                    "episodes": 3}


def build_runtime(goal: str, n_skills: int = 4, max_steps: int = 40) -> Runtime:
    from safetensors.torch import load_file

    gains = load_file(goal)["head.gain"].tolist()
    backend = DemoBackend(n_skills, max_steps)
    return Runtime(backend, backend.suite("line"), ModelGainPolicy(gains), "gains:" + ",".join(f"{g:.6f}" for g in gains))


def no_model_runtime(goal: str, n_skills: int = 4) -> Runtime:
    """The same world whose policy has no model() (diagnostics must refuse it)."""
    from safetensors.torch import load_file

    gains = load_file(goal)["head.gain"].tolist()
    backend = DemoBackend(n_skills, 40)
    return Runtime(backend, backend.suite("line"), GainPolicy(gains), "gains:" + ",".join(f"{g:.6f}" for g in gains))
