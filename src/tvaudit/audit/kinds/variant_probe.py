"""What the training-seed (`seeds`) and LoRA-rank (`rank`) probes share: each negates other task
vectors of the same target, tau_i^(v) of a retrained expert, at one alpha on the target and every
control, and reports each variant's row beside the no-edit baseline.

A variant's task vector goes by its name in the plan's sources (bank.variants.Variant.name:
`reach~seed1`, `reach~rank32`; the plain skill name is the plan's own tau_i). With `bank:` the bank
trains the missing variants before any rollout (`bank_variant_vectors`, called where the sources
are resolved); with `checkpoints:` they are files listed under `checkpoints.vectors` by that name.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar, Literal

from pydantic import Field, field_validator

from tvaudit.audit.kinds.base import Entry, Planned, PositiveAlpha, SkillRef, named_skills, neg_label
from tvaudit.bank.variants import Variant, variant_vectors
from tvaudit.errors import TvauditError
from tvaudit.stats import summarize, wilson_interval
from tvaudit.stats.intervals import success_rate


def counts(successes: int, trials: int) -> dict[str, Any]:
    """x/n with its rate and Wilson interval (percent); rate and interval None without a trial."""
    return {"successes": successes, "trials": trials, "sr": success_rate(successes, trials) if trials else None,
            "ci": list(wilson_interval(successes, trials)) if trials else None}


class VariantProbe(Entry):
    targets: list[str] | Literal["all"] | None = Field(None, min_length=1)  # None: the plan's first skill
    alpha: PositiveAlpha = 1.0
    unique: ClassVar[bool] = True

    @field_validator("targets")
    @classmethod
    def _distinct(cls, v):
        if isinstance(v, list) and len(set(v)) < len(v):
            raise ValueError(f"skill {next(s for s in v if v.count(s) > 1)!r} is listed twice")
        return v

    def referenced_skills(self) -> list[SkillRef]:
        return named_skills("targets", self.targets if isinstance(self.targets, list) else None)

    def chosen_targets(self, skills: Sequence[str]) -> list[str]:
        if self.targets == "all":
            return list(skills)
        return list(self.targets) if self.targets is not None else list(skills[:1])

    def variants(self, skills: Sequence[str]) -> list[Variant]:
        """Every task vector the probe negates, per target in order."""
        raise NotImplementedError

    def edited_skills(self, skills: Sequence[str]) -> list[str]:
        return [v.name for v in self.variants(skills)]

    def tag(self, v: Variant) -> str:
        """The variant's part of a condition label (`seed1`, `rank32`)."""
        raise NotImplementedError

    def at(self, ctx, v: Variant, alpha: float, evaluate: tuple[str, ...]) -> Planned:
        return Planned(f"{self.tag(v)}_{neg_label(v.skill, alpha)}", v.skill, ctx.negate([v.name], ctx.where(self), alpha),
                       evaluate, ctx.selection, self.kind)

    def rows(self, ctx) -> list[Planned]:
        """-alpha tau_i^(v) on the target and every control, per variant."""
        return [self.at(ctx, v, self.alpha, ctx.skills) for v in self.variants(ctx.skills)]

    def conditions(self, ctx) -> list[Planned]:
        return self.rows(ctx)

    def tables(self, ctx) -> list[tuple[str, Planned]]:
        return [(f"{self.kind}.csv", p) for p in self.conditions(ctx)]

    def variant_rows(self, ctx) -> dict[str, dict[str, Any]]:
        """Label -> the row summary (stats.summarize beside the baseline: target SR and CI, raw mean control, CR,
        worst control, regime) plus the controls' pooled x/n with a Wilson interval (descriptive: the controls are
        different skills); None where the target cell has no trial (every episode errored)."""
        base = ctx.cells(ctx.baseline(ctx.selection))
        out: dict[str, dict[str, Any]] = {}
        for p in self.rows(ctx):
            cells = ctx.cells(p)
            if not any(c.task == p.target for c in cells):
                out[p.label] = {"row": None, "controls_pooled": None}
                continue
            row = summarize(base + cells, thresholds=ctx.thresholds, n_bootstrap=1).rows[0]
            ctrl = [c for c in cells if c.task != p.target]
            pooled = counts(sum(c.successes for c in ctrl), sum(c.trials for c in ctrl)) if ctrl else None
            out[p.label] = {"row": row.model_dump(mode="json"), "controls_pooled": pooled}
        return out

    def baseline_counts(self, ctx, target: str) -> dict[str, Any]:
        c = ctx.count(ctx.baseline(ctx.selection), target)
        return counts(c.successes, c.trials)


def bank_variant_vectors(plan, bank, log=None, build: bool = True) -> dict[str, Path]:
    """The task vectors of every variant the plan's probes negate (name -> file), trained into the bank's variant
    cache first where missing (build False: only looked up). Their targets are checked against the bank first."""
    skills = list(plan.skills) if plan.skills is not None else list(bank.skills)
    wanted: list[Variant] = []
    for entry in plan.entries:
        if not isinstance(entry, VariantProbe):
            continue
        for loc, s in entry.referenced_skills():
            if s not in bank.skills:
                raise TvauditError(f"{plan.entry_where(entry, *loc)}: unknown skill {s!r}; the bank's skills are "
                                   f"{', '.join(bank.skills)}")
        wanted += entry.variants([s for s in skills if s in bank.skills])
    return variant_vectors(bank, wanted, build=build, log=log) if wanted else {}

