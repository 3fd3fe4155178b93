"""What a removal method is: its name, the data it needs at removal time and its objective.

An objective receives the model, a minibatch of the forget set (the target skill's
demonstrations), one of the retain set (the control skills') when the method reads it, the
rule and the run's generator, and returns the terms of its loss: "loss" (minimized) plus the
forget and retain losses it is built from (logged). A method without an objective is trained by
the model's own recipe (the leave-one-task-out oracle).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from tvaudit.policies.models import DemoBatch, LossModel
from tvaudit.training.removal.rules import RemovalRule

FORGET = "forget"
FORGET_RETAIN = "forget+retain"
FULL_RETRAIN = "full retrain"

Objective = Callable[[LossModel, DemoBatch, DemoBatch | None, RemovalRule, torch.Generator], dict[str, torch.Tensor]]


@dataclass(frozen=True)
class Method:
    name: str
    data: str  # removal-time data: FORGET, FORGET_RETAIN or FULL_RETRAIN
    objective: Objective | None  # None: the model's own training recipe, without the target
    rule_fields: tuple[str, ...] = ()  # method-specific fields of RemovalRule it reads (beta)
    cite: str = ""

    @property
    def uses_retain(self) -> bool:
        return self.data == FORGET_RETAIN
