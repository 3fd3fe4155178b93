"""DARE (Yu et al. 2024): drop entries at random, rescale survivors by 1/(1-p)."""

from __future__ import annotations

import torch

from tvaudit.vectors.registry import Context, Delta, derive_seed, register


def dare(tau: torch.Tensor, drop: float, generator: torch.Generator, rescale: bool = True) -> torch.Tensor:
    """Zero each entry with probability `drop`; survivors times 1/(1-drop) if rescale."""
    # masks are drawn on the CPU generator, so a vector cached on a GPU gets the same mask
    keep = (torch.rand(tau.shape, generator=generator) >= drop).to(tau.device)
    out = tau * keep
    return out.div_(1.0 - drop) if rescale else out


@register("dare")
def _dare(spec, ctx: Context) -> Delta:
    sign = 1.0 if spec.direction == "add" else -1.0

    def fn(key, taus):
        out, n = None, 0
        for j, tau in enumerate(taus):
            if tau is None:
                continue
            g = torch.Generator().manual_seed(derive_seed(spec.seed, j, key))
            d = dare(tau, spec.drop, g, spec.rescale)
            out = d if out is None else out.add_(d)
            n += 1
        if out is None:
            return None
        scale = sign * spec.alpha / (n if spec.how == "mean" else 1)
        return out.mul_(scale)

    return Delta(fn)
