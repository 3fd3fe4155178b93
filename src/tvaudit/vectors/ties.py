"""TIES merging (Yadav et al. 2023): trim, elect sign, disjoint mean, per tensor."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from tvaudit.vectors.registry import Context, Delta, register


def trim(tau: torch.Tensor, density: float) -> torch.Tensor:
    """Keep the int(density * numel) entries of largest magnitude, zero the rest."""
    k = int(density * tau.numel())
    if k >= tau.numel():
        return tau.clone()
    out = torch.zeros_like(tau)
    if k > 0:
        idx = torch.topk(tau.abs().reshape(-1), k, sorted=False).indices
        out.reshape(-1)[idx] = tau.reshape(-1)[idx]
    return out


def ties_merge(taus: Sequence[torch.Tensor], density: float) -> torch.Tensor:
    """Trimmed vectors; elected sign = sign of their sum (summed mass); mean over the
    entries that agree with the elected sign (0 where none does)."""
    trimmed = torch.stack([trim(t, density) for t in taus])
    elected = torch.sign(trimmed.sum(dim=0))
    agree = (torch.sign(trimmed) == elected) & (trimmed != 0)
    total = (trimmed * agree).sum(dim=0)
    count = agree.sum(dim=0)
    return torch.where(count > 0, total / count.clamp(min=1), torch.zeros_like(total))


@register("ties")
def _ties(spec, ctx: Context) -> Delta:
    sign = 1.0 if spec.direction == "add" else -1.0

    def fn(key, taus):
        present = [t for t in taus if t is not None]
        if not present:
            return None
        return ties_merge(present, spec.density).mul_(sign * spec.alpha)

    return Delta(fn)
