"""Open-loop action agreement (the paper's SmolVLA signal, Supp. H): the mean cosine between the
policy's predicted action and the demonstrator's on skill i's demonstration observations, under
theta_goal - alpha * tau_i along the negation alpha grid (alpha 0: theta_goal), beside the
closed-loop target SR the audit stored at the same alphas. Rows where either action is zero have
no cosine and are counted apart.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import Field

from tvaudit.audit.kinds import register
from tvaudit.diagnostics.base import DataProbe, Tick
from tvaudit.policies.models import DemoBatch
from tvaudit.vectors.apply import VectorCache, apply_inplace
from tvaudit.vectors.spec import NegateSpec

Alpha = Annotated[float, Field(ge=0, allow_inf_nan=False, strict=True)]


def action_cosine(policy, batch: DemoBatch, seed: int) -> tuple[float | None, int]:
    """(mean cosine over the rows where both actions are non-zero, number of such rows). A
    stochastic policy draws row r's noise from the stream of seed + r."""
    policy.reset([seed + r for r in range(len(batch))])
    predicted = np.asarray(policy.predict(dict(batch.obs), list(batch.instructions)), dtype=np.float64)[:, 0, :]
    demo = np.asarray(batch.actions, dtype=np.float64)
    norms = np.linalg.norm(predicted, axis=1) * np.linalg.norm(demo, axis=1)
    keep = norms > 0
    if not keep.any():
        return None, 0
    return float(np.mean(np.sum(predicted * demo, axis=1)[keep] / norms[keep])), int(keep.sum())


def action_agreement(policy, weights, vectors: Mapping[str, str | Path], data: Mapping[str, DemoBatch],
                     alphas: Sequence[float], seed: int, components: Sequence[str] | None = None,
                     cache: VectorCache | None = None, tick: Tick | None = None) -> dict[str, Any]:
    cache = cache or VectorCache()
    cosine: dict[str, list[float | None]] = {}
    rows: dict[str, list[int]] = {}
    for skill, path in vectors.items():
        cosine[skill], rows[skill] = [], []
        for a in alphas:
            if a == 0:
                c, n = action_cosine(policy, data[skill], seed)
            else:
                with apply_inplace(weights, NegateSpec(vectors=[path], alpha=a, components=components), cache):
                    c, n = action_cosine(policy, data[skill], seed)
            cosine[skill].append(c)
            rows[skill].append(n)
            if tick:
                tick()
    return {"alphas": list(alphas), "cosine": cosine, "rows_with_cosine": rows, "policy_seed": seed}


@register
class ActionAgreementEntry(DataProbe):
    """Predicted-vs-demonstrator action cosine along each target's negation alpha grid."""

    kind: Literal["action_agreement"] = "action_agreement"
    alphas: list[Alpha] | None = Field(None, min_length=1)  # default: 0 and the sweep's alphas (or 0.5 .. 1.5)
    components: list[str] | None = None
    section: ClassVar[str] = "action_agreement"
    reads: ClassVar[frozenset[str]] = frozenset({"vectors", "model", "demos", "outcomes"})

    def check(self, inputs, where: str) -> None:
        inputs.check_components(self.components, where)

    def grid(self, run) -> list[float]:
        if self.alphas is not None:
            return sorted(set(self.alphas))
        sweep = run.ctx.entry("sweep")
        return [0.0, *sorted(set(sweep.alphas if sweep is not None else (0.5, 0.75, 1.0, 1.25, 1.5)))]

    def units(self, run) -> int:
        return len(run.inputs.skills) * len(self.grid(run))

    def depends(self, run) -> Any:
        return run.target_sr_along(self.grid(run), self.components)

    def compute(self, run, tick: Tick) -> dict[str, Any]:
        inp = run.inputs
        data = inp.samples(self.samples, self.seed)
        grid = self.grid(run)
        out = action_agreement(inp.policy, inp.weights, {s: inp.vectors[s] for s in inp.skills}, data.batches,
                               grid, self.seed, self.components, inp.cache, tick)
        return {**out, "components": self.components, "target_sr": run.target_sr_along(grid, self.components),
                "data": run.data_record(data)}

    @classmethod
    def sections(cls, result, diagnostics):
        from tvaudit.diagnostics.figures import action_section

        return [action_section(result)]
