"""Linear CKA per layer (Kornblith et al. 2019; paper Supp. D, Table `tab:cka`): how similar the
hidden states of theta_goal and of the negated theta_goal - alpha * tau_i are on skill i's
demonstrations, at every hidden state the policy exposes (embedding output, every block, the
final norm). High CKA with the target suppressed reads as representations kept, access masked.

    CKA(X, Y) = ||Y_c^T X_c||_F^2 / (||X_c^T X_c||_F ||Y_c^T Y_c||_F),   X_c = X - mean_rows(X)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import torch

from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import PositiveAlpha
from tvaudit.diagnostics.base import DataProbe, Tick
from tvaudit.policies.models import DemoBatch
from tvaudit.vectors.apply import VectorCache, apply_inplace
from tvaudit.vectors.spec import NegateSpec


def linear_cka(x: np.ndarray | torch.Tensor, y: np.ndarray | torch.Tensor) -> float | None:
    """Linear CKA of two representations of the same n rows ([n, d1], [n, d2]); None if one is constant."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    x = x - x.mean(axis=0)
    y = y - y.mean(axis=0)
    denominator = np.linalg.norm(x.T @ x) * np.linalg.norm(y.T @ y)
    if denominator == 0:
        return None
    return float(np.linalg.norm(y.T @ x) ** 2 / denominator)


def cka_by_layer(model, weights, vectors: Mapping[str, str | Path], data: Mapping[str, DemoBatch], alpha: float,
                 layers: Sequence[str] | None = None, components: Sequence[str] | None = None,
                 cache: VectorCache | None = None, tick: Tick | None = None) -> dict[str, Any]:
    """Per target i (each skill of `vectors`): CKA(h_goal, h_negated) on skill i's data at every layer."""
    layers = list(layers or model.hidden_layers())
    cache = cache or VectorCache()
    targets = {}
    with torch.no_grad():
        for i, path in vectors.items():
            batch = data[i]
            before = model.hidden_states(batch.obs, batch.instructions, layers)
            with apply_inplace(weights, NegateSpec(vectors=[path], alpha=alpha, components=components), cache):
                after = model.hidden_states(batch.obs, batch.instructions, layers)
            values = [linear_cka(before[name], after[name]) for name in layers]
            present = [v for v in values if v is not None]
            targets[i] = {"values": values, "mean": float(np.mean(present)) if present else None,
                          "min": min(present) if present else None, "max": max(present) if present else None}
            if tick:
                tick()
    return {"alpha": alpha, "layers": layers, "components": None if components is None else list(components),
            "targets": targets}


@register
class CkaEntry(DataProbe):
    """CKA between theta_goal and each negated model, on its target's demonstrations, per layer."""

    kind: Literal["cka"] = "cka"
    alpha: PositiveAlpha | None = None  # default: the matrix's alpha (1.0 without a matrix)
    layers: list[str] | None = None  # default: every hidden state the policy exposes
    components: list[str] | None = None
    section: ClassVar[str] = "cka"

    def check(self, inputs, where: str) -> None:
        for layer in self.layers or ():
            inputs.check_layer(layer, where)
        inputs.check_components(self.components, where)

    def units(self, run) -> int:
        return len(run.inputs.skills)

    def compute(self, run, tick: Tick) -> dict[str, Any]:
        inp = run.inputs
        data = inp.samples(self.samples, self.seed)
        alpha = self.alpha if self.alpha is not None else run.matrix_alpha()
        out = cka_by_layer(inp.model, inp.weights, {s: inp.vectors[s] for s in inp.skills}, data.batches, alpha,
                           self.layers, self.components, inp.cache, tick)
        return {**out, "data": run.data_record(data)}

    @classmethod
    def sections(cls, result, diagnostics):
        from tvaudit.diagnostics.figures import cka_section

        return [cka_section(result)]
