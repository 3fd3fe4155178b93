"""What the rollout engine needs from an env backend.

A backend names suites of skills, gives each skill an instruction (and
paraphrases) and builds a ClosedLoopEnv that resets to the k-th fixed initial
state of that skill, with the episode's seed for anything else it randomizes.
Observations are dicts of numpy arrays (one env, no batch axis); the lockstep
runner (tvaudit.rollout.lockstep) stacks them for one batched policy call.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

SELECTION_SPLIT = range(0, 20)
HELDOUT_SPLIT = range(20, 40)


@dataclass(frozen=True)
class Skill:
    name: str
    instruction: str
    paraphrases: tuple[str, ...] = ()

    def prompt(self, paraphrase: int | None = None) -> str:
        """The canonical instruction (None) or paraphrase number `paraphrase` (0-based)."""
        if paraphrase is None:
            return self.instruction
        return self.paraphrases[paraphrase]


@dataclass(frozen=True)
class Suite:
    name: str
    skills: tuple[Skill, ...]
    max_steps: int  # per-episode step limit, recorded with every result

    def skill(self, name: str) -> Skill:
        for s in self.skills:
            if s.name == name:
                return s
        raise KeyError(name)

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.skills]


class ClosedLoopEnv(ABC):
    """One env for one skill; reset() returns it to the fixed initial state `init_index`."""

    skill: str
    init_index: int

    @abstractmethod
    def reset(self) -> None:
        """Return to the fixed initial state (including any settle / wait steps)."""

    @abstractmethod
    def observe(self) -> dict[str, np.ndarray]:
        """The current observation; may render, so the runner calls it only when the policy queries."""

    @abstractmethod
    def step(self, action: np.ndarray) -> bool:
        """Apply one action; True iff the task's success predicate holds after it."""

    def close(self) -> None:
        """Release simulator resources."""

    def render(self, size: int, camera: str | None = None) -> np.ndarray | None:
        """The current state as an RGB frame [size, size, 3] uint8, offscreen (replays render with it; call
        envs.render.choose_gl() before MuJoCo is imported); None once the episode's simulator is gone.
        Rendering reads the simulation and never changes it."""
        from tvaudit.errors import TvauditError

        raise TvauditError(f"{type(self).__name__} cannot render frames")


class EnvBackend(ABC):
    name: str
    stochastic: bool = False  # True: an episode's seed changes what the env does beyond its init state

    @abstractmethod
    def suite(self, name: str) -> Suite:
        """The suite `name`; an unknown name raises TvauditError listing the known ones."""

    @abstractmethod
    def suites(self) -> list[str]:
        """Names of the suites this backend provides."""

    def obs_spec(self, suite: str) -> dict[str, tuple[tuple[int, ...], str]] | None:
        """What observe() returns in `suite`: key -> (shape, dtype name); None: undeclared."""
        return None

    @abstractmethod
    def make_env(self, suite: str, skill: str, init_index: int, seed: int = 0) -> ClosedLoopEnv:
        """An env of `skill` at fixed initial state `init_index` (reset before use); `seed` drives whatever
        the backend randomizes beyond the init state (a deterministic backend ignores it)."""
