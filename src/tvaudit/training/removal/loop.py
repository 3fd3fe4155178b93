"""The one training loop of the removal baselines and the relearning probe.

AdamW on the model's trainable parameters at the rule's constant lr, the global gradient norm
clipped, every draw (rows, phrasings, a flow head's noise) from one generator seeded by the rule,
on one torch thread: the same rule gives bitwise the same parameters on the same machine. A
copy of the parameters is kept at every step budget of the run.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch

from tvaudit.errors import TvauditError
from tvaudit.policies.models import LossModel
from tvaudit.threads import torch_threads
from tvaudit.training.removal.rules import TrainRule

StepLoss = Callable[[], dict[str, torch.Tensor]]  # one step's loss terms: {"loss": scalar to minimize, ...}
MakeStep = Callable[[torch.Generator], StepLoss]  # binds the samplers and the loss noise to the run's generator


@dataclass
class Trained:
    """Parameters after each step budget of one run, the time to reach it and the loss curves."""

    states: dict[int, dict[str, torch.Tensor]] = field(default_factory=dict)
    wall_s: dict[int, float] = field(default_factory=dict)
    cpu_s: dict[int, float] = field(default_factory=dict)
    curves: dict[str, list[float]] = field(default_factory=dict)  # term -> its mean over every `log_every` steps


def check_budgets(budgets: Sequence[int]) -> list[int]:
    out = sorted(set(budgets))
    if not out or out[0] < 1 or any(not isinstance(b, int) or isinstance(b, bool) for b in out):
        raise TvauditError(f"step budgets must be positive integers, got {list(budgets)}")
    return out


def run(model: LossModel, make_step: MakeStep, budgets: Sequence[int], rule: TrainRule, what: str,
        log_every: int = 50) -> Trained:
    """Minimize the step's "loss" for max(budgets) steps; `what` names the run in errors."""
    budgets = check_budgets(budgets)
    if rule.lr is None:
        raise TvauditError(f"{what}: the rule's lr is not set")
    named = [(k, p) for k, p in model.named_parameters() if p.requires_grad]
    if not named:
        raise TvauditError(f"{what}: the model has no trainable parameters")
    params = [p for _, p in named]
    out = Trained()
    running: dict[str, list[float]] = {}
    with torch_threads(1):
        # fused: one kernel per step on CPU, about 3x faster than foreach for the embedded policy
        opt = torch.optim.AdamW(params, lr=rule.lr, weight_decay=rule.weight_decay, fused=True)
        g = torch.Generator().manual_seed(rule.seed)
        step_loss = make_step(g)
        t0, c0 = time.perf_counter(), time.process_time()
        for step in range(1, budgets[-1] + 1):
            terms = step_loss()
            loss = terms["loss"]
            if not math.isfinite(loss.item()):
                raise TvauditError(f"{what}: the loss is not finite at step {step} (diverged); lower the lr")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if rule.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(params, rule.grad_clip)
            opt.step()
            for name, value in terms.items():
                running.setdefault(name, []).append(value.item())
            if step % log_every == 0 or step == budgets[-1]:
                for name, values in running.items():
                    out.curves.setdefault(name, []).append(sum(values) / len(values))
                running = {}
            if step in budgets:
                out.wall_s[step] = time.perf_counter() - t0
                out.cpu_s[step] = time.process_time() - c0
                out.states[step] = {k: p.detach().clone() for k, p in named}
                if not all(torch.isfinite(t).all() for t in out.states[step].values()):
                    raise TvauditError(f"{what}: a parameter is not finite after {step} steps (diverged)")
    return out
