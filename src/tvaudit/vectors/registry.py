"""The operator registry: `op` name -> builder of a per-tensor delta function.

A builder receives the spec and a `Context` (the selected keys, a per-key reader of
the spec's vectors, and the float64 Gram matrix of those vectors when the operator
asked for it) and returns a `Delta`: the function key -> delta tensor (float32) that
the executor adds to the anchor, plus, for operators that are linear in the vectors,
the weights w with delta = sum_j w_j tau_j (so ||delta|| follows from the Gram).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from tvaudit.provenance import hashed_seed

TensorList = list  # list[torch.Tensor | None], one entry per spec vector (None: the vector lacks the key)


@dataclass
class Context:
    keys: list[str]  # the selected keys: where a delta may be non-zero
    read: Callable[[str], TensorList]  # key -> float32 tensors of the spec's vectors
    gram: np.ndarray | None  # float64 Gram of the spec's vectors over `keys`


@dataclass
class Delta:
    fn: Callable[[str, TensorList], torch.Tensor | None]
    weights: np.ndarray | None = None


@dataclass(frozen=True)
class Operator:
    build: Callable[[object, Context], Delta]
    needs_gram: bool = False


_OPERATORS: dict[str, Operator] = {}


def derive_seed(seed: int, *parts: object) -> int:
    """A 63-bit seed from (seed, parts...) for an operator's per-tensor randomness, which then does not depend on
    the order in which tensors are visited (the low 63 bits of the 64-bit hash, as every stored edit used)."""
    return hashed_seed(repr((int(seed), *parts)), bits=64) & ((1 << 63) - 1)


def register(name: str, needs_gram: bool = False):
    def deco(build: Callable[[object, Context], Delta]):
        _OPERATORS[name] = Operator(build, needs_gram)
        return build

    return deco


def operator(name: str) -> Operator:
    _load_all()
    return _OPERATORS[name]


def operator_names() -> list[str]:
    _load_all()
    return sorted(_OPERATORS)


def _load_all() -> None:
    # importing the operator modules registers them
    from tvaudit.vectors import compose, dare, negate, project, random, replace, ties  # noqa: F401
