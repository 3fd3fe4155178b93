"""The teacher-forced loss along the plan's edit paths (paper Supp. G: the composition path that
collapses the policy raises the loss less than the negation path that does not): at every point
of the `path` entry (the same edit specs its rollouts used), the imitation loss of skill a and of
skill b on their demonstration samples, beside the closed-loop SRs the audit stored.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import torch

from tvaudit.audit.kinds.path import PATHS, PathEntry
from tvaudit.diagnostics.base import Probe, Tick, derived_from
from tvaudit.policies.models import DemoBatch
from tvaudit.vectors.apply import VectorCache, apply_inplace


def loss(model, batch: DemoBatch, seed: int) -> float:
    """The teacher-forced loss of one batch (a flow head's noise from a generator seeded by `seed`)."""
    with torch.no_grad():
        return float(model.loss(batch, generator=torch.Generator().manual_seed(seed)))


def path_losses(model, weights, specs: Sequence[tuple[float, Any]], data: Mapping[str, DemoBatch], seed: int = 0,
                cache: VectorCache | None = None, tick: Tick | None = None) -> dict[str, list[float]]:
    """skill -> loss at each (beta, spec) of one path (spec None: theta_goal)."""
    cache = cache or VectorCache()
    out: dict[str, list[float]] = {s: [] for s in data}
    for _beta, spec in specs:
        if spec is None:
            values = {s: loss(model, b, seed) for s, b in data.items()}
        else:
            with apply_inplace(weights, spec, cache):
                values = {s: loss(model, b, seed) for s, b in data.items()}
        for s, v in values.items():
            out[s].append(v)
        if tick:
            tick()
    return out


@derived_from("path")
class PathLoss(Probe):
    """The `path` entry's diagnostic part (the entry itself lives in the audit layer: its rollouts
    go through the engine)."""

    section: ClassVar[str] = "paths"
    reads: ClassVar[frozenset[str]] = frozenset({"vectors", "model", "demos"})

    def __init__(self, entry: PathEntry):
        self.entry = entry
        self.kind = entry.kind

    def check(self, inputs, where: str) -> None:
        inputs.check_components(self.entry.components, where)

    def units(self, run) -> int:
        return len(self.entry.chosen(run.ctx.skills)) * len(PATHS) * len(self.entry.betas)

    def data_settings(self) -> tuple[int, int]:
        return self.entry.samples, self.entry.data_seed

    def config(self) -> dict[str, Any]:
        return self.entry.model_dump(mode="json")

    def compute(self, run, tick: Tick) -> dict[str, Any]:
        e, ctx, inp = self.entry, run.ctx, run.inputs
        data = inp.samples(e.samples, e.data_seed)
        pairs = []
        for a, b in e.chosen(ctx.skills):
            entry: dict[str, Any] = {"a": a, "b": b}
            for path in PATHS:
                points = [(beta, e.point(ctx, path, a, b, beta).spec) for beta in e.betas]
                losses = path_losses(inp.model, inp.weights, points, {a: data[a], b: data[b]}, e.data_seed,
                                     inp.cache, tick)
                entry[path] = {"betas": list(e.betas), "loss_a": losses[a], "loss_b": losses[b]}
            pairs.append(entry)
        return {"loss": "teacher-forced imitation loss of each skill's demonstration sample", "pairs": pairs,
                "data": run.data_record(data)}
