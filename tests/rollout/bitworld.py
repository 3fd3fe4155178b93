"""A closed-loop test world that notices every bit of every action.

The env keeps a 39-d state (the embedded policy's input) that each action moves, and an episode
succeeds at the first step whose action bytes hash below a threshold: a single flipped bit in any
action of an episode changes its hash chain, hence its step count. Rolling an embedded policy out
here checks that its actions, not just its successes, are the same under two runs.
"""

from __future__ import annotations

import hashlib

import numpy as np

from tvaudit.envs.base import ClosedLoopEnv, EnvBackend, Skill, Suite
from tvaudit.errors import TvauditError
from tvaudit.rollout.conditions import FileHasher
from tvaudit.rollout.runtime import Runtime

SKILLS = ("s0", "s1", "s2")


class BitEnv(ClosedLoopEnv):
    def __init__(self, skill: str, init_index: int, hit_below: int):
        self.skill, self.init_index = skill, init_index
        self.hit_below = hit_below
        self.state = np.zeros(39, np.float32)
        self.chain = b""

    def reset(self) -> None:
        rng = np.random.default_rng([SKILLS.index(self.skill), self.init_index])
        self.state = rng.uniform(-0.5, 0.5, 39).astype(np.float32)
        self.chain = b""

    def observe(self) -> dict[str, np.ndarray]:
        return {"state": self.state.copy()}

    def step(self, action: np.ndarray) -> bool:
        a = np.asarray(action, np.float32).reshape(4)
        self.state[:4] = np.clip(self.state[:4] + 0.05 * a, -1, 1)
        self.chain = hashlib.sha256(self.chain + a.tobytes()).digest()
        return self.chain[0] < self.hit_below


class BitBackend(EnvBackend):
    name = "bits"

    def __init__(self, hit_below: int = 8, max_steps: int = 60):
        self._suite = Suite("bits", tuple(Skill(s, f"do {s}") for s in SKILLS), max_steps)
        self.hit_below = hit_below

    def suite(self, name: str) -> Suite:
        if name != "bits":
            raise TvauditError(f"no suite {name!r}; known: bits")
        return self._suite

    def suites(self) -> list[str]:
        return ["bits"]

    def obs_spec(self, suite: str):
        return {"state": ((39,), "float32")}

    def make_env(self, suite: str, skill: str, init_index: int, seed: int = 0) -> ClosedLoopEnv:
        self.suite(suite).skill(skill)
        return BitEnv(skill, init_index, self.hit_below)


def build_runtime(goal: str, hit_below: int = 8, max_steps: int = 60) -> Runtime:
    """The embedded policy of checkpoint `goal` in the bit world (a plan's `runtime.factory`)."""
    from pathlib import Path

    from tvaudit.policies.embedded import EmbeddedPolicy

    backend = BitBackend(hit_below, max_steps)
    return Runtime(backend, backend.suite("bits"), EmbeddedPolicy.from_checkpoint(goal),
                   f"sha256:{FileHasher()(Path(goal))}")
