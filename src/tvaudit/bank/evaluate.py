"""No-edit success of a bank: theta_goal and theta_base on every skill, each expert on its own skill.

Every model is rolled out on the same fixed init indices (default: the selection split 0-19), all
envs of one model in one lockstep batch, at the suite's step limit, through the audit's episode
runner (an errored episode is rerun once, and left out of the trials if it errors again); each
x/n gets a 95% Wilson interval.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from tvaudit.bank.bank import Bank
from tvaudit.envs.base import SELECTION_SPLIT
from tvaudit.envs.metaworld import MetaWorldBackend
from tvaudit.policies.base import Policy
from tvaudit.rollout.episodes import Episode, run_episodes
from tvaudit.stats import wilson_interval


@dataclass(frozen=True)
class EvalRow:
    model: str  # goal | base | expert
    skill: str
    successes: int
    trials: int
    ci: tuple[float, float] | None  # Wilson 95%, in percent as the summary's cells (None without a trial)
    mean_steps: float
    max_steps: int

    @property
    def rate(self) -> float | None:
        return self.successes / self.trials if self.trials else None


def rollout_counts(backend: MetaWorldBackend, suite: str, skills: Sequence[str], policy: Policy,
                   init_indices: Sequence[int]) -> dict[str, tuple[int, int, float]]:
    """skill -> (successes, trials, mean steps) of one lockstep batch over every (skill, init index);
    errored episodes are not trials."""
    results = run_episodes(backend, backend.suite(suite), policy, [Episode(skill, k) for skill in skills for k in init_indices])
    out = {}
    for skill in skills:
        mine = [r.outcome for r in results if r.episode.skill == skill and r.counts]
        out[skill] = (sum(o.success for o in mine), len(mine), float(np.mean([o.steps for o in mine])) if mine else float("nan"))
    return out


def _row(model: str, skill: str, counts: tuple[int, int, float], max_steps: int) -> EvalRow:
    x, n, steps = counts
    return EvalRow(model, skill, x, n, wilson_interval(x, n) if n else None, steps, max_steps)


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
