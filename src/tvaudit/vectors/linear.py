"""Weighted sums of task vectors: the arithmetic under negate, add and compose."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from tvaudit.vectors.registry import Delta


def weighted_sum(taus: Sequence[torch.Tensor | None], weights: Sequence[float]) -> torch.Tensor | None:
    """sum_j w_j * tau_j over the vectors that have this tensor (float32); None if none has it."""
    out = None
    for tau, w in zip(taus, weights):
        if tau is None or w == 0:
            continue
        out = tau * float(w) if out is None else out.add_(tau, alpha=float(w))
    return out


def linear_delta(weights: Sequence[float]) -> Delta:
    w = np.asarray(weights, dtype=np.float64)
    return Delta(lambda key, taus: weighted_sum(taus, w), weights=w)
