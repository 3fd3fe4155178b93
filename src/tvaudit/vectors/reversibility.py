"""Reversibility of a negation in finite precision: ((theta - alpha tau) + alpha tau) vs theta.

Each precision rounds theta to that dtype first, stores the edited weights in that
dtype (as a checkpoint would), adds alpha * tau back in float32 and rounds again.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from tvaudit.errors import TvauditError
from tvaudit.vectors.spec import check_alpha
from tvaudit.weights.source import TensorSource

_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


@dataclass
class RoundTrip:
    dtype: str
    max_abs_diff: float
    n_changed: int
    n_weights: int  # all floating weights of theta
    n_edited: int  # weights in tensors that tau touches

    @property
    def frac_changed(self) -> float:
        return self.n_changed / self.n_weights if self.n_weights else 0.0

    def to_dict(self) -> dict:
        return {**asdict(self), "frac_changed": self.frac_changed}


def round_trip(theta: torch.Tensor, tau: torch.Tensor, alpha: float, dtype: torch.dtype) -> tuple[float, int]:
    """(max |restored - theta|, number of entries that changed) for one tensor."""
    th = theta.to(dtype)
    step = tau.float() * alpha
    edited = (th.float() - step).to(dtype)
    restored = (edited.float() + step).to(dtype)
    changed = restored != th
    diff = (restored.float() - th.float()).abs()
    return (float(diff.max()) if diff.numel() else 0.0), int(changed.sum())


def reversibility(theta: TensorSource, tau: TensorSource, alpha: float,
                  dtypes: tuple[str, ...] = ("float32", "bfloat16")) -> dict[str, dict]:
    """Round-trip figures per precision, streamed one tensor at a time."""
    check_alpha("reversibility", alpha)
    unknown = [d for d in dtypes if d not in _DTYPES]
    if unknown:
        raise TvauditError(f"reversibility: unknown dtype(s) {unknown}; use {sorted(_DTYPES)}")
    extra = sorted(set(tau.keys()) - set(theta.keys()))
    if extra:
        raise TvauditError(f"{tau.path}: {len(extra)} keys are not in {theta.path} (first: {extra[:5]})")
    res = {d: RoundTrip(d, 0.0, 0, 0, 0) for d in dtypes}
    for key in theta.keys():
        info = theta.info(key)
        if not info.dtype.is_floating_point:
            continue
        n = 1
        for s in info.shape:
            n *= s
        for r in res.values():
            r.n_weights += n
        if key not in tau:
            continue
        if tuple(tau.info(key).shape) != tuple(info.shape):
            raise TvauditError(f"{tau.path}: {key!r} has shape {tau.info(key).shape}, {theta.path} has {info.shape}")
        th, t = theta.get(key), tau.get(key)
        for d, r in res.items():
            m, c = round_trip(th, t, alpha, _DTYPES[d])
            r.max_abs_diff = max(r.max_abs_diff, m)
            r.n_changed += c
            r.n_edited += n
    return {d: r.to_dict() for d, r in res.items()}
