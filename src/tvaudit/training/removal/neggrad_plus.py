"""NegGrad+ (Kurmanji et al. 2023, the SCRUB paper): beta * L_retain - (1 - beta) * L_forget."""

from __future__ import annotations

from tvaudit.training.removal import register
from tvaudit.training.removal.base import FORGET_RETAIN, Method


def _objective(model, forget, retain, rule, g):
    lf, lr = model.loss(forget, g), model.loss(retain, g)
    return {"loss": rule.beta * lr - (1 - rule.beta) * lf, "forget": lf, "retain": lr}


register(Method("neggrad_plus", FORGET_RETAIN, _objective, rule_fields=("beta",), cite="Kurmanji et al. 2023"))
