"""A seeded Gaussian direction norm-matched to a task vector (the direction control)."""

from __future__ import annotations

import math

import torch

from tvaudit.vectors.gram import sq_norm as _sq
from tvaudit.vectors.registry import Context, Delta, derive_seed, register


def gaussian_like(shape: tuple[int, ...], seed: int, key: str) -> torch.Tensor:
    """N(0, 1) entries, seeded by (seed, key): the same tensor whatever the visiting order."""
    g = torch.Generator().manual_seed(derive_seed(seed, "random", key))
    return torch.randn(shape, generator=g, dtype=torch.float32)


@register("random")
def _random(spec, ctx: Context) -> Delta:
    sign = 1.0 if spec.direction == "add" else -1.0
    scale = None
    if spec.match == "global":
        # first pass: ||tau||^2 and ||r||^2 over the selected tensors where tau is non-zero
        tau_sq = r_sq = 0.0
        for key in ctx.keys:
            tau = ctx.read(key)[0]
            if tau is None:
                continue
            t_sq = _sq(tau)
            if t_sq > 0:
                tau_sq += t_sq
                r_sq += _sq(gaussian_like(tuple(tau.shape), spec.seed, key))
        scale = math.sqrt(tau_sq / r_sq) if r_sq > 0 else 0.0

    def fn(key, taus):
        tau = taus[0]
        if tau is None:
            return None
        t_sq = _sq(tau)
        if t_sq == 0:
            return None
        r = gaussian_like(tuple(tau.shape), spec.seed, key)
        s = scale if scale is not None else math.sqrt(t_sq / _sq(r))
        return r.mul_(sign * spec.alpha * s)

    return Delta(fn)
