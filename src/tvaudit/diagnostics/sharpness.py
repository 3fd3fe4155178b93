"""Sampled perturbation sensitivity, the paper's "sharpness" (Supp. A "Metric definitions", D, G):

    sens(theta) = max_n [L(theta + delta_n) - L(theta)] / L(theta),   n = 1..20,

L the teacher-forced loss on a fixed minibatch of demonstrations. A sampled maximum over Gaussian
perturbations, not a worst-case inner maximization. delta_n = scale * z_n with z_n ~ N(0, I) per
parameter tensor, drawn from a generator seeded by (seed, n), so every model and every variant
sees the same z_n; the variants differ in the scale:

    absolute          eps
    adaptive (ASAM)   eps * |theta|              (per coordinate)
    filter            eps * ||theta_t|| / sqrt(dim_t)   (per tensor t)

Beside each: the absolute increase max_n [L(theta + delta_n) - L(theta)] (no base-loss
denominator) and ||theta||. Models: each expert theta_base + tau_i on its own skill's data,
theta_goal on all skills' data, each negated theta_goal - alpha * tau_i on its target's data.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
import torch
from pydantic import Field

from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import PositiveAlpha, Seed, Trials
from tvaudit.diagnostics.base import DataProbe, Tick
from tvaudit.policies.models import DemoBatch
from tvaudit.provenance import hashed_seed
from tvaudit.vectors.apply import VectorCache, apply_inplace
from tvaudit.vectors.spec import ComposeSpec, NegateSpec

VARIANTS = ("absolute", "adaptive", "filter")
Variant = Literal["absolute", "adaptive", "filter"]
EXPERT, GOAL, NEGATED = "expert", "goal", "negated"


def noise_seed(seed: int, n: int) -> int:
    """The generator seed of perturbation n (shared by every model and variant)."""
    return hashed_seed(f"{seed}:{n}")


def perturbation_scale(theta: torch.Tensor, variant: str, eps: float) -> torch.Tensor | float:
    if variant == "absolute":
        return eps
    if variant == "adaptive":
        return eps * theta.abs()
    if variant == "filter":
        return eps * float(torch.linalg.vector_norm(theta.double())) / math.sqrt(theta.numel())
    raise ValueError(f"unknown sharpness variant {variant!r}; known: {', '.join(VARIANTS)}")


def _loss(model, batch: DemoBatch, loss_seed: int) -> float:
    return float(model.loss(batch, generator=torch.Generator().manual_seed(loss_seed)))


def perturbation_sensitivity(model, batch: DemoBatch, n: int = 20, eps: float = 0.01,
                             variants: Sequence[str] = VARIANTS, seed: int = 0, loss_seed: int = 0) -> dict[str, Any]:
    """sens and the absolute increase per variant for the model's current parameters (restored
    bitwise afterwards). The loss's own noise (a flow head's) comes from a generator seeded by
    loss_seed at every evaluation, so L(theta + delta) and L(theta) differ only by delta."""
    params = [p for _, p in model.named_parameters()]
    originals = [p.detach().clone() for p in params]
    increases: dict[str, list[float]] = {v: [] for v in variants}
    with torch.no_grad():
        base = _loss(model, batch, loss_seed)
        try:
            for k in range(n):
                g = torch.Generator().manual_seed(noise_seed(seed, k))
                z = [torch.randn(p.shape, generator=g, dtype=torch.float32) for p in params]
                for v in variants:
                    for p, o, zt in zip(params, originals, z, strict=True):
                        p.copy_(o + perturbation_scale(o, v, eps) * zt)
                    increases[v].append(_loss(model, batch, loss_seed) - base)
        finally:
            for p, o in zip(params, originals, strict=True):
                p.copy_(o)
    norm = math.sqrt(sum(float(torch.sum(o.double() ** 2)) for o in originals))
    out: dict[str, Any] = {"loss": base, "weight_norm": norm}
    for v in variants:
        top = max(increases[v])
        out[v] = {"sens": top / base if base > 0 else None, "max_increase": top}
    return out


def sharpness_by_model(model, weights, vectors: Mapping[str, str | Path], base: str | Path | None,
                       data: Mapping[str, DemoBatch], pooled: DemoBatch, alpha: float, n: int, eps: float,
                       variants: Sequence[str], seed: int, cache: VectorCache | None = None,
                       tick: Tick | None = None) -> list[dict[str, Any]]:
    """One record per model: the experts (if theta_base is known), theta_goal, the negated models."""
    cache = cache or VectorCache()

    def measure(kind: str, skill: str | None, batch: DemoBatch, on: str) -> dict[str, Any]:
        r = perturbation_sensitivity(model, batch, n, eps, variants, seed)
        if tick:
            tick()
        return {"model": kind, "skill": skill, "data": on, "rows": len(batch), **r}

    records = []
    if base is not None:
        for s, path in vectors.items():
            spec = ComposeSpec(anchor="base", base=base, vectors=[path], how="sum", alpha=1.0)
            with apply_inplace(weights, spec, cache):
                records.append(measure(EXPERT, s, data[s], s))
    records.append(measure(GOAL, None, pooled, "all"))
    for s, path in vectors.items():
        with apply_inplace(weights, NegateSpec(vectors=[path], alpha=alpha), cache):
            records.append(measure(NEGATED, s, data[s], s))
    return records


def by_type(records: Sequence[dict[str, Any]], variants: Sequence[str]) -> dict[str, Any]:
    """Per model type: the mean (and range) of sens and of the absolute increase per variant, mean ||theta||."""
    out: dict[str, Any] = {}
    for kind in (EXPERT, GOAL, NEGATED):
        group = [r for r in records if r["model"] == kind]
        if not group:
            continue
        entry: dict[str, Any] = {"models": len(group), "weight_norm": float(np.mean([r["weight_norm"] for r in group])),
                                 "loss": float(np.mean([r["loss"] for r in group]))}
        for v in variants:
            sens = [r[v]["sens"] for r in group if r[v]["sens"] is not None]
            inc = [r[v]["max_increase"] for r in group]
            entry[v] = {"sens": float(np.mean(sens)) if sens else None,
                        "sens_range": [min(sens), max(sens)] if sens else None,
                        "max_increase": float(np.mean(inc))}
        out[kind] = entry
    return out


@register
class SharpnessEntry(DataProbe):
    """Sampled perturbation sensitivity of every expert, theta_goal and every negated model."""

    kind: Literal["sharpness"] = "sharpness"
    n: Trials = 20  # perturbations per model
    eps: Annotated[float, Field(gt=0, allow_inf_nan=False, strict=True)] = 0.01
    variants: list[Variant] = Field(default_factory=lambda: list(VARIANTS), min_length=1)
    alpha: PositiveAlpha | None = None  # of the negated models; default: the matrix's alpha
    noise_seed: Seed = 0
    section: ClassVar[str] = "sharpness"

    def units(self, run) -> int:
        k = len(run.inputs.skills)
        return k * (2 if run.inputs.base is not None else 1) + 1

    def compute(self, run, tick: Tick) -> dict[str, Any]:
        inp = run.inputs
        data = inp.samples(self.samples, self.seed)
        alpha = self.alpha if self.alpha is not None else run.matrix_alpha()
        records = sharpness_by_model(inp.model, inp.weights, {s: inp.vectors[s] for s in inp.skills}, inp.base,
                                     data.batches, data.pooled(inp.skills), alpha, self.n, self.eps, self.variants,
                                     self.noise_seed, inp.cache, tick)
        return {"n": self.n, "eps": self.eps, "variants": list(self.variants), "alpha": alpha,
                "noise_seed": self.noise_seed, "experts": "theta_base + tau_i" if inp.base is not None else
                "not measured: the plan gives no theta_base", "models": records,
                "by_type": by_type(records, self.variants), "data": run.data_record(data)}

    @classmethod
    def sections(cls, result, diagnostics):
        from tvaudit.diagnostics.figures import sharpness_section

        return [sharpness_section(result)]
