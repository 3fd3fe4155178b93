"""DAgger-style relabelling: roll the learner out, label the states it visits with the scripted
expert, add them to the training set. Cloned policies drift into states the demonstrations never
show (compounding error); this puts those states into the data.

Rollouts reuse the lockstep runner through a policy wrapper that records every queried state.
Init indices come from a range disjoint from the evaluation splits and the demonstrations.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np

from tvaudit.envs.lockstep import run_lockstep
from tvaudit.envs.metaworld import MetaWorldBackend, scripted_expert
from tvaudit.policies.base import Policy

DAGGER_INDEX_START = 5000


class RecordingPolicy(Policy):
    """Passes predict through and keeps (instruction, state) of every query."""

    def __init__(self, inner: Policy):
        self.inner = inner
        self.chunk_size = inner.chunk_size
        self.records: list[tuple[str, np.ndarray]] = []

    def reset(self) -> None:
        self.inner.reset()

    def predict(self, obs, instructions):
        for text, state in zip(instructions, obs["state"]):
            self.records.append((text, np.array(state)))
        return self.inner.predict(obs, instructions)


def dagger_indices(round_: int, episodes: int) -> range:
    start = DAGGER_INDEX_START + 1000 * round_
    return range(start, start + episodes)


def relabel_round(backend: MetaWorldBackend, suite: str, skills: Sequence[str], policy: Policy, round_: int,
                  episodes: int) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], dict[str, float]]:
    """Roll `policy` out on `episodes` states per skill; returns per skill (states, expert labels), success rate."""
    s = backend.suite(suite)
    envs, prompts, owner = [], [], {}
    for skill in skills:
        text = s.skill(skill).instruction
        owner[text] = skill
        for k in dagger_indices(round_, episodes):
            envs.append(backend.make_env(suite, skill, k))
            prompts.append(text)
    rec = RecordingPolicy(policy)
    try:
        outcomes = run_lockstep(envs, rec, prompts, s.max_steps)
    finally:
        for env in envs:
            env.close()
    experts = {skill: scripted_expert(skill) for skill in skills}
    per_skill: dict[str, tuple[list, list]] = {skill: ([], []) for skill in skills}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for text, state in rec.records:
            skill = owner[text]
            per_skill[skill][0].append(state)
            per_skill[skill][1].append(np.clip(experts[skill].get_action(state.astype(np.float64)), -1.0, 1.0))
    rates = {skill: float(np.mean([o.success for o, p in zip(outcomes, prompts) if owner[p] == skill])) for skill in skills}
    data = {k: (np.asarray(v[0], np.float32).reshape(-1, 39), np.asarray(v[1], np.float32).reshape(-1, 4)) for k, v in per_skill.items()}
    return data, rates
