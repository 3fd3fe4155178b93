"""Checks that run before anything is computed or written; each raises TvauditError naming keys and counts."""

from __future__ import annotations

from collections.abc import Iterable

import torch

from tvaudit.errors import TvauditError
from tvaudit.weights.source import TensorSource

FIRST = 5  # how many names an error message lists


def _keys(x: TensorSource | Iterable[str]) -> set[str]:
    return set(x.keys()) if isinstance(x, TensorSource) else set(x)


def _label(what: str, x) -> str:
    return f"{what} ({x.path})" if isinstance(x, TensorSource) else what


def _first(keys: set[str]) -> str:
    names = sorted(keys)
    more = f", ... ({len(names) - FIRST} more)" if len(names) > FIRST else ""
    return ", ".join(names[:FIRST]) + more


def check_same_keys(a: TensorSource | Iterable[str], b: TensorSource | Iterable[str], what_a: str, what_b: str) -> None:
    """a and b hold exactly the same keys."""
    ka, kb = _keys(a), _keys(b)
    only_a, only_b = ka - kb, kb - ka
    if only_a or only_b:
        parts = []
        if only_a:
            parts.append(f"{len(only_a)} keys only in {what_a} (first: {_first(only_a)})")
        if only_b:
            parts.append(f"{len(only_b)} keys only in {what_b} (first: {_first(only_b)})")
        raise TvauditError(
            f"{_label(what_a, a)} and {_label(what_b, b)} do not hold the same tensors: {'; '.join(parts)}. "
            "Both must come from the same architecture"
        )


def check_subset(
    sub: TensorSource | Iterable[str], sup: TensorSource | Iterable[str], what_sub: str, what_sup: str
) -> None:
    """Every key of sub is in sup."""
    extra = _keys(sub) - _keys(sup)
    if extra:
        raise TvauditError(
            f"{len(extra)} keys of {_label(what_sub, sub)} are missing from {_label(what_sup, sup)} "
            f"(first: {_first(extra)}); are they from the same architecture and key naming?"
        )


def check_shapes(
    a: TensorSource, b: TensorSource, what_a: str, what_b: str, keys: Iterable[str] | None = None
) -> None:
    """Tensors present in both (or the given keys) have the same shape."""
    common = sorted(set(keys) if keys is not None else _keys(a) & _keys(b))
    bad = [(k, tuple(a.info(k).shape), tuple(b.info(k).shape)) for k in common]
    bad = [x for x in bad if x[1] != x[2]]
    if bad:
        key, sa, sb = bad[0]
        more = f" ({len(bad)} keys differ in shape; first shown)" if len(bad) > 1 else ""
        raise TvauditError(
            f"shape mismatch for {key!r}: {_label(what_a, a)} has {sa}, {_label(what_b, b)} has {sb}{more}"
        )


def check_finite(tensor: torch.Tensor, key: str, where: str) -> None:
    """No NaN or infinity in a floating tensor."""
    if tensor.is_floating_point() and not torch.isfinite(tensor).all():
        bad = (~torch.isfinite(tensor)).sum().item()
        raise TvauditError(
            f"{where}: tensor {key!r} has {bad} non-finite values (NaN or inf) of {tensor.numel()}; "
            "the checkpoint is broken or the arithmetic overflowed"
        )
