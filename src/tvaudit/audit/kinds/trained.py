"""What the `unlearn` and `relearn` kinds share: the embedded bank they train on, the default
target, negation's alpha, trained checkpoints as conditions, and the training jobs.

A trained checkpoint becomes a condition through the `replace` edit: its weights replace the
resident theta_goal's in place (exactly) and are reverted bitwise, so workers never reload a
model, and its content hash is part of the condition id. A kind starts a job while it plans, once
the results the job depends on are complete (the default target waits for the matrix); the job
trains in the run's background (bank.removal.Trainer) while the rounds roll out what needs no
checkpoint, and its conditions join the first round planned after it finished. Every request of
such a condition waits for the same job (an E1 row and a relearning start at k = 0 can share one),
so its lockstep batches do not depend on which round that is. Jobs are cached by content, so
planning again, a resumed run or a repeated one finds them and neither retrains nor rolls
anything out twice.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

from tvaudit.audit.kinds.base import Planned
from tvaudit.bank.removal import Found, Job, bank_at, ensure, recipe_steps
from tvaudit.training.removal import TrainRule, get_method, resolved

log = logging.getLogger("tvaudit.training")

FIRST_SEPARATION_ROW = ("the first separation row of the matrix in suite order, else the first target whose negation "
                        "at its alpha* separates on the selection states")


def needs_bank(plan: Any, kind: str) -> None:
    if plan.bank is None:
        raise ValueError(f"a `{kind}` entry trains on the embedded bank's demonstrations and recipe (`bank:`); for "
                         "a policy of your own, run tvaudit.training.removal with your model's loss and demonstrations")


def bank(ctx):
    """The plan's embedded bank (theta_goal's directory; its files were checked when the run opened it)."""
    return bank_at(ctx.sources.goal.parent)


def first_separation_row(ctx) -> list[str] | None:
    """[the first separation row of the matrix], else [the first target that separates at its alpha*] (a matrix at
    one alpha may separate no row where each target's own alpha* does), or [] if none separates; None until the
    rule can be read. Either is fixed on the selection states, before any E1 rollout."""
    rows = ctx.entry("matrix").separation_rows(ctx)
    if rows is None or rows or ctx.entry("sweep") is None:
        return None if rows is None else rows[:1]
    rows = ctx.entry("sweep").separation_rows(ctx)
    return None if rows is None else rows[:1]


def negation_alpha(ctx, alpha: float | None, target: str) -> tuple[bool, float | None]:
    """(decided, alpha): the entry's alpha, else the sweep's alpha* once the sweep has decided it
    (None where the target gets none)."""
    if alpha is not None:
        return True, alpha
    stars = ctx.entry("sweep").alpha_star(ctx)
    return (False, None) if stars is None else (True, stars.get(target))


def negation(ctx, where: str, target: str, alpha: float, evaluate, indices, kind: str, label: str) -> Planned:
    """theta_goal - alpha * tau_target: the same condition as the sweep's and heldout's at that alpha."""
    return Planned(label, target, ctx.negate([target], where, alpha), evaluate, indices, kind)


def replacement(ctx, where: str, label: str, target: str, path, evaluate, indices, kind: str) -> Planned:
    """A trained checkpoint as a condition: theta_goal replaced by it in place."""
    return Planned(label, target, ctx.spec({"op": "replace", "checkpoint": str(path)}, where), evaluate, indices, kind)


def rule_for(ctx, rule: TrainRule) -> TrainRule:
    """The rule with `lr: null` resolved to the lr theta_goal was fine-tuned with (the bank's goal_lr)."""
    return resolved(rule, bank(ctx).config.goal_lr)


def removal_job(ctx, method: str, target: str, rule: TrainRule, budgets: Sequence[int]) -> Job:
    b = bank(ctx)
    if get_method(method).objective is None:
        return Job("retrain", str(b.root), method, target, (recipe_steps(b.config),))
    controls = tuple(s for s in ctx.skills if s != target)
    return Job("unlearn", str(b.root), method, target, tuple(sorted(budgets)), rule_for(ctx, rule).model_dump_json(),
               controls)


def train(ctx, jobs: Sequence[Job]) -> list[Found | None]:
    """Each job's (checkpoints per budget, manifest); the missing ones start training in the run's background
    (None until they are cached), or train now where the context has no trainer."""
    return ensure(jobs, log=log.info) if ctx.trainer is None else ctx.trainer.results(jobs)


