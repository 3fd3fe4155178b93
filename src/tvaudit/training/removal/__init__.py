"""Removal baselines: the data-dependent alternatives to task-vector negation (the paper's E1),
and the fine-tuning of the relearning probe.

One method per module, registered here by name (like the edit operators): the removal-time data
it reads and its objective on any model that implements policies.models.LossModel (named
parameters and a differentiable loss on a DemoBatch). All of them train with the one loop of
loop.py, from a seeded rule (rules.py); `unlearn` returns the parameters at every step budget of
one run, `finetune` (relearning) likewise. Writing checkpoints and caching them is the caller's
(the embedded bank: tvaudit.bank.removal).
"""

from __future__ import annotations

from collections.abc import Sequence

from tvaudit.errors import TvauditError, closest
from tvaudit.policies.models import LossModel
from tvaudit.training.removal.base import FORGET, FORGET_RETAIN, FULL_RETRAIN, Method
from tvaudit.training.removal.data import DemoSet
from tvaudit.training.removal.loop import Trained, run
from tvaudit.training.removal.rules import RemovalRule, TrainRule, resolved

METHODS: dict[str, Method] = {}


def register(method: Method) -> Method:
    if method.name in METHODS and METHODS[method.name] is not method:
        raise TypeError(f"removal method {method.name!r} is registered twice")
    METHODS[method.name] = method
    return method


def method_names() -> list[str]:
    return list(METHODS)


def get_method(name: str) -> Method:
    if name not in METHODS:
        close = closest(name, METHODS)
        raise TvauditError(f"unknown removal method {name!r}" + (f"; did you mean {close!r}?" if close else "")
                           + f" (known: {', '.join(METHODS)})")
    return METHODS[name]


def unlearn(model: LossModel, method: str, forget: DemoSet, retain: DemoSet | None, rule: RemovalRule,
            budgets: Sequence[int]) -> Trained:
    """Run a gradient removal method from the model's current weights (theta_goal): the parameters
    after each budget of the one run (the model's own end at the last budget's)."""
    m = get_method(method)
    if m.objective is None:
        raise TvauditError(f"{m.name}: trained by the model's own recipe, not by the removal loop "
                           "(the embedded bank: tvaudit.bank.removal)")
    if m.uses_retain and retain is None:
        raise TvauditError(f"{m.name} needs a retain set (the control skills' demonstrations)")

    def make_step(g):
        draw_forget = forget.sampler(g)
        draw_retain = retain.sampler(g) if m.uses_retain else None

        def step():
            f = draw_forget(rule.batch_size)
            r = draw_retain(rule.batch_size) if draw_retain is not None else None
            return m.objective(model, f, r, rule, g)

        return step

    return run(model, make_step, budgets, rule, m.name)


def finetune(model: LossModel, data: DemoSet, rule: TrainRule, steps: Sequence[int], what: str = "relearn") -> Trained:
    """Plain descent on `data` (the relearning probe's rule: the target's demonstrations)."""

    def make_step(g):
        draw = data.sampler(g)
        return lambda: {"loss": model.loss(draw(rule.batch_size), g)}

    return run(model, make_step, steps, rule, what)


__all__ = ["FORGET", "FORGET_RETAIN", "FULL_RETRAIN", "METHODS", "DemoSet", "Method", "RemovalRule", "TrainRule",
           "Trained", "finetune", "get_method", "method_names", "register", "resolved", "unlearn"]

# the built-in methods, registered in the paper's order
from tvaudit.training.removal import neggrad  # noqa: F401, I001
from tvaudit.training.removal import neggrad_plus  # noqa: F401
from tvaudit.training.removal import graddiff  # noqa: F401
from tvaudit.training.removal import retrain  # noqa: F401
