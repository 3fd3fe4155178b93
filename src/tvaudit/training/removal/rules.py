"""The training rules of the removal baselines and of the relearning probe (documented defaults).

Defaults, from the methods' papers and the benchmarks that run them (TOFU, open-unlearning):
AdamW (betas 0.9 / 0.999) with weight decay 0.01, 32 rows per data term and step, and the
learning rate the model was fine-tuned with (TOFU unlearns at its fine-tuning lr; for the
embedded bank that is theta_goal's `goal_lr`, which the audit fills in for `lr: null`). The lr
is constant, so the checkpoint at N steps of one run is the checkpoint of an N-step run; the
global gradient norm is clipped at 1.0, as theta_goal's own training does, which bounds each
ascent step; the forget loss itself is not clipped (ascent on an unbounded loss is the method).
NegGrad+ weighs retain against forget with beta 0.95 (the SCRUB code's default).
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False, strict=False)]


class TrainRule(BaseModel):
    """One fine-tuning rule: optimizer settings, batch and seed (every generator is seeded from it)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    lr: PositiveFloat | None = None  # None: the lr theta_goal was fine-tuned with (the caller resolves it)
    batch_size: Annotated[int, Field(gt=0, strict=True)] = 32
    weight_decay: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.01
    grad_clip: PositiveFloat | None = 1.0  # max global gradient norm; None: no clipping
    seed: Annotated[int, Field(ge=0, lt=2**63, strict=True)] = 0


class RemovalRule(TrainRule):
    beta: Annotated[float, Field(gt=0, lt=1, allow_inf_nan=False)] = 0.95  # NegGrad+ only


def resolved(rule: TrainRule, lr: float) -> TrainRule:
    """The rule with `lr: None` replaced by `lr` (the model's own fine-tuning lr)."""
    return rule if rule.lr is not None else rule.model_copy(update={"lr": lr})
