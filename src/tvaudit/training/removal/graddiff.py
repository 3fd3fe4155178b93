"""Gradient Difference (Liu et al. 2022, "Continual Learning and Private Unlearning"):
L_retain - L_forget, equal weights."""

from __future__ import annotations

from tvaudit.training.removal import register
from tvaudit.training.removal.base import FORGET_RETAIN, Method


def _objective(model, forget, retain, rule, g):
    lf, lr = model.loss(forget, g), model.loss(retain, g)
    return {"loss": lr - lf, "forget": lf, "retain": lr}


register(Method("graddiff", FORGET_RETAIN, _objective, cite="Liu et al. 2022"))
