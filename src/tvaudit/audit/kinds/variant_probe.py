"""What the training-seed (`seeds`) and LoRA-rank (`rank`) probes share: each negates other task
vectors of the same target, tau_i^(v) of a retrained expert, at one alpha on the target and every
control, and reports each variant's row beside the no-edit baseline.

A variant's task vector goes by its name in the plan's sources (bank.variants.Variant.name:
`reach~seed1`, `reach~rank32`; the plain skill name is the plan's own tau_i). With `bank:` the bank
trains the missing variants before any rollout (`bank_variants`, which the resolver of the sources
calls); with `checkpoints:` they are files listed under `checkpoints.vectors` by that name.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar, Literal

from pydantic import Field, field_validator

from tvaudit.audit.kinds.base import Entry, Planned, PositiveAlpha, SectionModel, SkillRef, named_skills, neg_label
from tvaudit.bank.variants import Variant
from tvaudit.errors import TvauditError
from tvaudit.report.sections import Section
from tvaudit.report.tables import ci, pct, xn
from tvaudit.stats import cell_counts, summarize
from tvaudit.stats.schema import Counts, RowSummary
from tvaudit.stats.taxonomy import regime_label

POOLED_NOTE = ("Control x/n pools the trials of every control skill, so its Wilson interval is descriptive (the "
               "controls are different skills); the raw mean control and CR are the matrix's statistics.")
ROW_HEADER = ["Target x/n", "Target SR % [95% CI]", "Controls x/n (pooled)", "Controls SR % [95% CI] (pooled)",
              "Raw mean ctrl %", "CR %", "Worst ctrl % (task)", "Regime"]


class VariantRow(SectionModel):
    """One variant's negation at alpha, as `variant_rows` gives it."""

    row: RowSummary | None  # stats.summarize's row beside the baseline; None: the target cell has no trial
    controls_pooled: Counts | None  # every control's trials pooled (descriptive: the controls are different skills)


class VariantProbe(Entry):
    targets: list[str] | Literal["all"] | None = Field(None, min_length=1)  # None: the plan's first skill
    alpha: PositiveAlpha = 1.0
    unique: ClassVar[bool] = True
    title: ClassVar[str]  # its report section's heading
    study_note: ClassVar[str]  # what its tables show, in a study's combined report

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

    def bank_variants(self, plan, bank_skills: Sequence[str]) -> list[Variant]:
        """The variants of the plan's skills that the bank has, after checking the targets against the bank."""
        for loc, s in self.referenced_skills():
            if s not in bank_skills:
                raise TvauditError(f"{plan.entry_where(self, *loc)}: unknown skill {s!r}; the bank's skills are "
                                   f"{', '.join(bank_skills)}")
        skills = list(plan.skills) if plan.skills is not None else list(bank_skills)
        return self.variants([s for s in skills if s in bank_skills])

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
            pooled = cell_counts(sum(c.successes for c in ctrl), sum(c.trials for c in ctrl)) if ctrl else None
            out[p.label] = {"row": row.model_dump(mode="json"), "controls_pooled": pooled}
        return out

    def baseline_counts(self, ctx, target: str) -> dict[str, Any]:
        return ctx.cell(ctx.baseline(ctx.selection), target)

    @classmethod
    def targets_of(cls, summary) -> list:
        """The section's targets, typed (none where the summary has no section)."""
        section = cls.read_section(summary)
        return [] if section is None else section.root

    @classmethod
    def study_section(cls, pairs):
        """Every pair's tables of this probe under one heading, each caption led by its pair."""
        tables = tuple((f"{title}, {caption}", t) for title, summary in pairs
                       for target in cls.targets_of(summary) for caption, t in cls.target_tables(target))
        if not tables:
            return None
        return Section(cls.title, cls.study_note + " " + POOLED_NOTE, tables)

    @classmethod
    def target_tables(cls, target: Any) -> list[tuple[str, Any]]:
        """The tables of one target of this probe's summary section."""
        raise NotImplementedError


def sr_ci(c: Counts | None) -> str:
    return "—" if c is None or c.sr is None else f"{c.sr:.1f} {ci(c.ci)}"


def row_cells(v: VariantRow) -> list[str]:
    """Target and controls of one variant's row (ROW_HEADER): x/n, SR [CI], pooled controls, raw mean, CR, worst,
    regime."""
    r, pooled = v.row, v.controls_pooled
    if r is None:
        return ["no trials", "—", xn(pooled), sr_ci(pooled), "—", "—", "—", "—"]
    worst = "—" if r.worst_control is None else f"{r.worst_control:.1f} ({r.worst_control_task})"
    return [f"{r.target_successes}/{r.target_trials}", f"{r.target_sr:.1f} {ci(r.target_ci)}", xn(pooled),
            sr_ci(pooled), pct(r.raw_mean_control), pct(r.normalized_retention), worst, regime_label(r.regime)]
