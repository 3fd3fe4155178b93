"""Negation (single, multi-skill, sequential) and addition of task vectors."""

from __future__ import annotations

from tvaudit.vectors.linear import linear_delta
from tvaudit.vectors.registry import Context, Delta, register


def negation_weights(n: int, alpha: float) -> list[float]:
    """theta_goal - alpha * sum_S tau_i."""
    return [-alpha] * n


@register("negate")
def _negate(spec, ctx: Context) -> Delta:
    return linear_delta(negation_weights(len(spec.vectors), spec.effective_alpha))


@register("sequential_negate")
def _sequential(spec, ctx: Context) -> Delta:
    # ((theta - a1 tau1) - a2 tau2) ...: in float32 the order only changes rounding,
    # and the steps are accumulated before one final cast to the output dtype
    return linear_delta([-s.alpha for s in spec.steps])


@register("add")
def _add(spec, ctx: Context) -> Delta:
    return linear_delta([spec.alpha] * len(spec.vectors))
