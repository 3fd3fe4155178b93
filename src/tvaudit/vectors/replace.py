"""Replacement by a checkpoint: no delta; the checkpoint is the anchor the edit writes (vectors.apply)."""

from __future__ import annotations

from tvaudit.vectors.linear import linear_delta
from tvaudit.vectors.registry import Context, Delta, register


@register("replace")
def _replace(spec, ctx: Context) -> Delta:
    return linear_delta([])
