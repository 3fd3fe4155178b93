"""Composition onto an anchor (theta_goal or theta_base) by mean or sum."""

from __future__ import annotations

from tvaudit.vectors.linear import linear_delta
from tvaudit.vectors.registry import Context, Delta, register


def composition_weights(n: int, how: str, alpha: float) -> list[float]:
    """anchor + alpha * mean_i tau_i  (how='mean')  or  anchor + alpha * sum_i tau_i."""
    return [alpha / n if how == "mean" else alpha] * n


@register("compose")
def _compose(spec, ctx: Context) -> Delta:
    return linear_delta(composition_weights(len(spec.vectors), spec.how, spec.alpha))
