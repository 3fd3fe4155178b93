"""The leave-one-task-out retraining oracle: the model's own training recipe on every skill but the
target, so it never sees one row of it. Its training is the recipe's owner's (the embedded bank:
tvaudit.bank.removal); this entry names it and its cost."""

from __future__ import annotations

from tvaudit.training.removal import register
from tvaudit.training.removal.base import FULL_RETRAIN, Method

register(Method("retrain", FULL_RETRAIN, None, cite="leave-one-task-out oracle"))
