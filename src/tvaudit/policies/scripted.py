"""Meta-World's scripted experts behind the Policy interface (the throughput reference and the
DAgger relabeller). The expert of each env is chosen by its instruction."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tvaudit.envs.base import Suite
from tvaudit.envs.metaworld import OBS_DIM, scripted_expert
from tvaudit.errors import TvauditError
from tvaudit.policies.base import Policy


class ScriptedExpertPolicy(Policy):
    chunk_size = 1

    def __init__(self, suite: Suite):
        self._skill_of = {}
        for s in suite.skills:
            for text in (s.instruction, *s.paraphrases):
                self._skill_of[text] = s.name
        self._experts = {s.name: scripted_expert(s.name) for s in suite.skills}

    def predict(self, obs: dict[str, np.ndarray], instructions: Sequence[str]) -> np.ndarray:
        states = np.asarray(obs["state"], dtype=np.float64)
        out = np.empty((len(instructions), 1, 4), dtype=np.float32)
        for row, text in enumerate(instructions):
            skill = self._skill_of.get(text)
            if skill is None:
                raise TvauditError(f"scripted expert: no skill has the instruction {text!r}")
            out[row, 0] = np.clip(self._experts[skill].get_action(states[row, :OBS_DIM]), -1.0, 1.0)
        return out
