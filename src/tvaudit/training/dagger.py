"""DAgger-style relabelling: roll the learner out, label the states it visits with the scripted
expert, add them to the training set. Cloned policies drift into states the demonstrations never
show (compounding error); this puts those states into the data.

Rollouts go through the audit's episode runner (rollout.episodes: one lockstep batch, errored
episodes rerun once and then left out) with an env wrapper that records every state the policy
sees. Init indices come from a range disjoint from the evaluation splits and the demonstrations.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np

from tvaudit.envs.base import ClosedLoopEnv
from tvaudit.envs.metaworld import MetaWorldBackend
from tvaudit.envs.metaworld_expert import scripted_expert
from tvaudit.errors import TvauditError
from tvaudit.policies.base import Policy
from tvaudit.rollout.episodes import Episode, run_episodes
from tvaudit.training.demos import expert_action

Relabel = Literal["all", "failed"]

DAGGER_INDEX_START = 5000


class RecordingEnv(ClosedLoopEnv):
    """Passes an env through and keeps every state the policy was shown (observe is called once per query)."""

    def __init__(self, inner: ClosedLoopEnv):
        self.inner, self.skill, self.init_index = inner, inner.skill, inner.init_index
        self.states: list[np.ndarray] = []

    def reset(self) -> None:
        self.inner.reset()

    def observe(self) -> dict[str, np.ndarray]:
        obs = self.inner.observe()
        self.states.append(np.array(obs["state"]))
        return obs

    def step(self, action: np.ndarray) -> bool:
        return self.inner.step(action)

    def close(self) -> None:
        self.inner.close()


def dagger_indices(round_: int, episodes: int) -> range:
    start = DAGGER_INDEX_START + 1000 * round_
    return range(start, start + episodes)


def relabel_round(backend: MetaWorldBackend, suite: str, skills: Sequence[str], policy: Policy, round_: int,
                  episodes: int, relabel: Relabel = "all") -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], dict[str, float]]:
    """Roll `policy` out on `episodes` states per skill; returns per skill (states, expert labels) of the episodes
    chosen by `relabel` ("all", or only the "failed" ones), and the success rate of all of them."""
    s = backend.suite(suite)
    planned = [Episode(skill, k) for skill in skills for k in dagger_indices(round_, episodes)]
    order = {e: i for i, e in enumerate(planned)}
    results = sorted(run_episodes(backend, s, policy, planned, wrap=RecordingEnv), key=lambda r: order[r.episode])
    counted = [r for r in results if r.counts]  # an episode that errored twice is no rollout of the policy
    experts = {skill: scripted_expert(skill) for skill in skills}
    kept = [r.env for r in counted if relabel == "all" or not r.outcome.success]
    per_skill: dict[str, list[np.ndarray]] = {skill: [] for skill in skills}
    for t in range(max((len(env.states) for env in kept), default=0)):  # in the order lockstep queried them
        for env in kept:
            if t < len(env.states):
                per_skill[env.skill].append(env.states[t])
    data = {}
    for skill, states in per_skill.items():
        states = np.asarray(states, np.float32).reshape(-1, 39)
        labels = [expert_action(experts[skill], x.astype(np.float64)) for x in states]
        data[skill] = (states, np.asarray(labels, np.float32).reshape(-1, 4))
    rates = {}
    for skill in skills:
        mine = [r.outcome.success for r in counted if r.episode.skill == skill]
        if not mine:
            raise TvauditError(f"DAgger round {round_}: every rollout of {skill!r} errored twice; see the env's errors")
        rates[skill] = float(np.mean(mine))
    return data, rates
