"""Float64 Gram accumulation over flattened tensors, in bounded-memory chunks."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

_CHUNK = 1 << 22  # elements per vector per step: n * 32 MiB of float64 at most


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
