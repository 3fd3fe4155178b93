"""No-edit success of a bank: theta_goal and theta_base on every skill, each expert on its own skill.

Every model is rolled out on the same fixed init indices (default: the selection split 0-19), all
envs of one model in one lockstep batch, at the suite's step limit; each x/n gets a 95% Wilson
interval.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from statsmodels.stats.proportion import proportion_confint

from tvaudit.bank.build import Bank
from tvaudit.envs.base import SELECTION_SPLIT
from tvaudit.envs.lockstep import run_lockstep
from tvaudit.envs.metaworld import MetaWorldBackend
from tvaudit.policies.base import Policy


@dataclass(frozen=True)
class EvalRow:
    model: str  # goal | base | expert
    skill: str
    successes: int
    trials: int
    ci_low: float  # Wilson 95%, as a fraction
    ci_high: float
    mean_steps: float
    max_steps: int

    @property
    def rate(self) -> float:
        return self.successes / self.trials


def rollout_counts(backend: MetaWorldBackend, suite: str, skills: Sequence[str], policy: Policy,
                   init_indices: Sequence[int]) -> dict[str, tuple[int, int, float]]:
    """skill -> (successes, trials, mean steps) of one lockstep batch over every (skill, init index)."""
    s = backend.suite(suite)
    pairs = [(skill, k) for skill in skills for k in init_indices]
    envs = [backend.make_env(suite, skill, k) for skill, k in pairs]
    try:
        outcomes = run_lockstep(envs, policy, [s.skill(skill).instruction for skill, _ in pairs], s.max_steps)
    finally:
        for env in envs:
            env.close()
    out = {}
    for skill in skills:
        mine = [o for (sk, _), o in zip(pairs, outcomes) if sk == skill]
        out[skill] = (sum(o.success and o.error is None for o in mine), len(mine), float(np.mean([o.steps for o in mine])))
    return out


def _row(model: str, skill: str, counts: tuple[int, int, float], max_steps: int) -> EvalRow:
    x, n, steps = counts
    lo, hi = proportion_confint(x, n, alpha=0.05, method="wilson")
    return EvalRow(model, skill, x, n, float(lo), float(hi), steps, max_steps)


def evaluate_bank(bank: Bank, init_indices: Sequence[int] = SELECTION_SPLIT, models: Sequence[str] = ("goal", "base", "experts"),
                  log: Callable[[str], None] | None = None) -> list[EvalRow]:
    backend = MetaWorldBackend()
    suite = bank.config.suite
    max_steps = backend.suite(suite).max_steps
    log = log or (lambda _m: None)
    rows: list[EvalRow] = []
    for model in models:
        t0 = time.perf_counter()
        if model == "experts":
            for skill in bank.skills:
                counts = rollout_counts(backend, suite, [skill], bank.policy(skill), init_indices)
                rows.append(_row("expert", skill, counts[skill], max_steps))
        else:
            counts = rollout_counts(backend, suite, bank.skills, bank.policy(model), init_indices)
            rows.extend(_row(model, skill, counts[skill], max_steps) for skill in bank.skills)
        log(f"{model}: {time.perf_counter() - t0:.1f}s")
    return rows
