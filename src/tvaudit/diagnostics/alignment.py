"""Alignment score AS_i (paper Eq. `eq:alignment_score`, Listing `lst:core`): how far the probe
step theta_goal - eps * tau_i moves the hidden state h on skill i's demonstrations, over the mean
of how far it moves h on every other skill's,

    AS_i = E_{x~D_i} ||h(theta_goal - eps tau_i; x) - h(theta_goal; x)||
           / (1/(N-1)) sum_{k != i} E_{x~D_k} ||h(theta_goal - eps tau_i; x) - h(theta_goal; x)||,

per eps and averaged over eps. Forward-only: no rollout and no negation outcome enters it. h is
the final VLM hidden state by default (any layer the policy exposes), and the probe step may be
restricted to components (the paper's language-model-only variant).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
import torch
from pydantic import Field

from tvaudit.audit.kinds import register
from tvaudit.diagnostics.base import DataProbe, Tick
from tvaudit.errors import TvauditError
from tvaudit.policies.models import DemoBatch
from tvaudit.vectors.apply import VectorCache, apply_inplace
from tvaudit.vectors.spec import NegateSpec

DEFAULT_EPS = (0.1, 0.2, 0.3, 0.4, 0.5)
Eps = Annotated[float, Field(gt=0, allow_inf_nan=False, strict=True)]


def hidden(model, batch: DemoBatch, layer: str) -> torch.Tensor:
    return model.hidden_states(batch.obs, batch.instructions, [layer])[layer]


def mean_shift(after: torch.Tensor, before: torch.Tensor) -> float:
    """E_x ||h_after(x) - h_before(x)|| (float64)."""
    return float(torch.linalg.vector_norm((after.double() - before.double()), dim=-1).mean())


def _ratio(own: float, others: Sequence[float]) -> float | None:
    denominator = float(np.mean(others))
    return own / denominator if denominator > 0 else None


def alignment_scores(model, weights, vectors: Mapping[str, str | Path], data: Mapping[str, DemoBatch],
                     eps: Sequence[float], layer: str, components: Sequence[str] | None = None,
                     cache: VectorCache | None = None, tick: Tick | None = None) -> dict[str, Any]:
    """AS_i per eps and its mean over eps for every skill of `vectors` (each with its data), and the
    per-cell shifts E_x ||dh|| of skill k's inputs under the probe step of tau_i."""
    skills = list(vectors)
    if len(skills) < 2:
        raise TvauditError("the alignment score compares a skill with the others: it needs at least two skills")
    cache = cache or VectorCache()
    with torch.no_grad():
        before = {k: hidden(model, data[k], layer) for k in skills}
        shift: dict[str, dict[str, list[float]]] = {i: {k: [] for k in skills} for i in skills}
        for i in skills:
            for e in eps:
                spec = NegateSpec(vectors=[vectors[i]], alpha=e, components=components)
                with apply_inplace(weights, spec, cache):
                    for k in skills:
                        shift[i][k].append(mean_shift(hidden(model, data[k], layer), before[k]))
                if tick:
                    tick()
    scores = {i: [_ratio(shift[i][i][n], [shift[i][k][n] for k in skills if k != i]) for n in range(len(eps))]
              for i in skills}
    mean = {i: None if None in s else float(np.mean(s)) for i, s in scores.items()}
    return {"eps": list(eps), "layer": layer, "components": None if components is None else list(components),
            "scores": scores, "mean": mean, "shift": shift}


@register
class AlignmentEntry(DataProbe):
    """The alignment score of every plan skill (paper Supp. A, E)."""

    kind: Literal["alignment"] = "alignment"
    eps: list[Eps] = Field(default_factory=lambda: list(DEFAULT_EPS), min_length=1)
    layer: str | None = None  # default: the policy's last hidden layer (the final VLM state)
    components: list[str] | None = None  # restrict the probe step (e.g. [vlm]: the language-model-only variant)
    section: ClassVar[str] = "alignment"

    def check(self, inputs, where: str) -> None:
        if self.layer is not None:
            inputs.check_layer(self.layer, where)
        inputs.check_components(self.components, where)

    def units(self, run) -> int:
        return len(run.inputs.skills) * len(self.eps)

    def compute(self, run, tick: Tick) -> dict[str, Any]:
        inp = run.inputs
        data = inp.samples(self.samples, self.seed)
        layer = self.layer or inp.hidden_layers()[-1]
        out = alignment_scores(inp.model, inp.weights, {s: inp.vectors[s] for s in inp.skills}, data.batches,
                               self.eps, layer, self.components, inp.cache, tick)
        return {**out, "data": run.data_record(data)}

    @classmethod
    def sections(cls, result, diagnostics):
        from tvaudit.diagnostics.figures import alignment_section

        return [alignment_section(result, diagnostics.get("calibration"))]
