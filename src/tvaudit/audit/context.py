"""The read-only view an entry kind plans and summarizes from: the plan, its sources, the suite,
the stored counts, and how a planned condition becomes a content-identified one."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tvaudit.audit.counts import Count, CountsView
from tvaudit.audit.kinds.base import BASELINE, Entry, Planned
from tvaudit.audit.plan import AuditPlan
from tvaudit.audit.sources import Sources
from tvaudit.envs.base import Suite
from tvaudit.errors import TvauditError
from tvaudit.provenance import canonical_json
from tvaudit.rollout.conditions import Condition, FileHasher, make_condition
from tvaudit.stats import Cell, Thresholds, cell_counts, success_rate
from tvaudit.vectors.spec import PATH_FIELDS, parse_spec

if TYPE_CHECKING:
    from tvaudit.bank.removal import Trainer


@dataclass
class Binder:
    """Planned condition -> content-identified Condition (file hashes memoized)."""

    identity: str
    hasher: FileHasher = field(default_factory=FileHasher)
    _memo: dict[tuple, Condition] = field(default_factory=dict)

    def __call__(self, p: Planned) -> Condition:
        spec = None if p.spec is None else canonical_json(p.spec.model_dump(mode="json"))
        key = (p.label, p.target, spec, p.paraphrase)
        if key not in self._memo:
            self._memo[key] = make_condition(p.label, p.spec, self.identity, self.hasher, p.target, p.paraphrase)
        return self._memo[key]


@dataclass(frozen=True)
class Context:
    plan: AuditPlan
    sources: Sources
    suite: Suite
    skills: tuple[str, ...]
    counts: CountsView
    bind: Binder
    trainer: Trainer | None = None  # the run's background training (None: a kind that trains waits for it)

    # the plan ------------------------------------------------------------------
    @property
    def selection(self) -> tuple[int, ...]:
        return self.plan.selection_indices

    def heldout(self, trials: int | None = None) -> tuple[int, ...]:
        return self.plan.heldout_indices(trials)

    @property
    def thresholds(self) -> Thresholds:
        return self.plan.thresholds

    def entry(self, kind: str) -> Entry | None:
        return self.plan.first(kind)

    def where(self, entry: Entry, *loc: str | int) -> str:
        return self.plan.entry_where(entry, *loc)

    # building conditions ----------------------------------------------------------
    def baseline(self, indices: Sequence[int]) -> Planned:
        return Planned(BASELINE, None, None, self.skills, tuple(indices), "baseline")

    def vector(self, skill: str, where: str) -> str:
        return str(self.sources.vector(skill, where))

    def base_checkpoint(self, where: str) -> str:
        return str(self.sources.base_checkpoint(where))

    def negate(self, skills: Sequence[str], where: str, alpha: float | None = None, alpha_single: float = 1.0,
               **restrict: Any):
        """The negation spec theta_goal - alpha * sum tau_i (alpha_single / sqrt(n) without alpha)."""
        data: dict[str, Any] = {"op": "negate", "vectors": [self.vector(s, where) for s in skills], **restrict}
        if alpha is not None:
            data["alpha"] = alpha
        else:
            data["alpha_single"] = alpha_single
        return parse_spec(data, where)

    def spec(self, data: dict[str, Any], where: str):
        """An edit spec with `tau:<skill>` -> that skill's task vector, and `base` as a checkpoint path
        (`base:`, `goal:`, a vector) -> theta_base."""
        spec = parse_spec(self._resolve_refs(data, where, False), where)
        for path in spec.inputs():
            if not Path(path).exists():
                raise TvauditError(f"{where}: input checkpoint {path} does not exist")
        return spec

    def _resolve_refs(self, value: Any, where: str, is_path: bool) -> Any:
        if isinstance(value, str):
            if value.startswith("tau:"):
                return self.vector(value[4:], where)
            return self.base_checkpoint(where) if is_path and value == "base" else value
        if isinstance(value, list):
            return [self._resolve_refs(v, where, is_path) for v in value]
        if isinstance(value, dict):
            return {k: self._resolve_refs(v, where, k in PATH_FIELDS) for k, v in value.items()}
        return value

    # reading results --------------------------------------------------------------
    def condition(self, p: Planned) -> Condition:
        return self.bind(p)

    def count(self, p: Planned, skill: str) -> Count:
        return self.counts.count(self.bind(p).condition_id, skill, p.indices)

    def sr(self, p: Planned, skill: str) -> float | None:
        """SR of `skill` under `p` in percent, None while it has no trial."""
        c = self.count(p, skill)
        return success_rate(c.successes, c.trials) if c.trials else None

    def mean_control_sr(self, p: Planned, target: str) -> float | None:
        """Raw mean control SR % of `p` over every plan skill but `target` (None while one has no trial)."""
        ctrl = [self.sr(p, s) for s in self.skills if s != target]
        return sum(ctrl) / len(ctrl) if ctrl and None not in ctrl else None

    def complete(self, p: Planned, skills: Sequence[str] | None = None) -> bool:
        """Whether every episode of `p` (on `skills`, default its own) is stored."""
        return all(self.count(p, s).missing == 0 for s in (p.evaluate if skills is None else skills))

    def cells(self, p: Planned) -> list[Cell]:
        """The cells of `p` that have trials."""
        out = []
        for skill in p.evaluate:
            c = self.count(p, skill)
            if c.trials:
                out.append(Cell(p.label, p.target, skill, c.successes, c.trials))
        return out

    def cell(self, p: Planned, skill: str) -> dict[str, Any]:
        """`skill` under `p` as summary.json writes a cell (stats.cell_counts)."""
        c = self.count(p, skill)
        return cell_counts(c.successes, c.trials)

    def cell_counts(self, p: Planned) -> dict[str, dict[str, Any]]:
        """Every evaluated skill of `p` with a trial, as summary.json writes a cell."""
        return {c.task: cell_counts(c.successes, c.trials) for c in self.cells(p)}

    def probe_summary(self, p: Planned) -> dict[str, Any]:
        cond = self.bind(p)
        return {"entry": p.entry, "label": p.label, "target": p.target, "paraphrase": p.paraphrase,
                "condition_id": cond.condition_id,
                "spec": None if cond.spec is None else cond.spec.model_dump(mode="json"),
                "cells": self.cell_counts(p)}
