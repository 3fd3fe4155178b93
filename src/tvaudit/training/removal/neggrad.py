"""NegGrad (Graves et al. 2021, "Amnesiac Machine Learning"): gradient ascent on the forget set."""

from __future__ import annotations

from tvaudit.training.removal import register
from tvaudit.training.removal.base import FORGET, Method


def _objective(model, forget, retain, rule, g):
    lf = model.loss(forget, g)
    return {"loss": -lf, "forget": lf}


register(Method("neggrad", FORGET, _objective, cite="Graves et al. 2021"))
