"""Float64 Gram accumulation over flattened tensors, in bounded-memory chunks."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

_CHUNK = 1 << 22  # elements per vector per step: n * 32 MiB of float64 at most
_DIFF_CHUNK = 1 << 20  # elements per step of sq_distance: 2 x 8 MiB of float64


def accumulate_gram(gram: np.ndarray, tensors: Sequence[torch.Tensor | None]) -> None:
    """gram[i, j] += <t_i, t_j> in float64; a missing tensor (None) counts as zeros."""
    idx = [i for i, t in enumerate(tensors) if t is not None]
    if not idx:
        return
    flat = [tensors[i].reshape(-1) for i in idx]
    n = flat[0].numel()
    block = np.zeros((len(idx), len(idx)))
    for lo in range(0, n, _CHUNK):
        x = torch.stack([f[lo : lo + _CHUNK] for f in flat]).to(torch.float64)
        block += (x @ x.T).numpy()
    gram[np.ix_(idx, idx)] += block


def sq_norm(t: torch.Tensor) -> float:
    """||t||^2 accumulated in float64."""
    return float(torch.linalg.vector_norm(t, dtype=torch.float64)) ** 2


def sq_distance(a: torch.Tensor, b: torch.Tensor | None = None) -> torch.Tensor:
    """||a - b||^2 (||a||^2 without b) as a 0-dim float64 tensor on a's device (no host sync).
    Both sides are widened to float64 in bounded chunks, so the result is zero only where
    a == b, a tiny difference does not underflow to 0 when squared, and memory stays bounded."""
    fa = a.reshape(-1)
    fb = None if b is None else b.reshape(-1)
    parts = []
    for lo in range(0, fa.numel(), _DIFF_CHUNK):
        d = fa[lo : lo + _DIFF_CHUNK].double()
        if fb is not None:
            d -= fb[lo : lo + _DIFF_CHUNK].to(fa.device, torch.float64)
        parts.append(torch.dot(d, d))
    if len(parts) == 1:
        return parts[0]
    return torch.stack(parts).sum() if parts else torch.zeros((), dtype=torch.float64, device=fa.device)
