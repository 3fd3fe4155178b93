"""`seeds`: the training-seed robustness probe (paper, Supp. B, `tab:multiseed`).

The target's expert trained under `count` independent seeds (replicate 0 is the plan's own tau_i,
the one the matrix negates; replicates 1.. are retrained by the bank with other seeds for LoRA
init, minibatch order and DAgger rollouts), each tau_i^(s) negated at `alpha` on the target and
every control, and a per-seed alpha sweep of the target alone. Per seed: target and control SR
with Wilson intervals, the regime, and the suppression threshold, the smallest swept alpha whose
target SR is at or below the plan's suppressed threshold (none where no swept alpha suppresses).
Every seed is reported, suppressed at `alpha` or not (seeds.csv, summary `seeds`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Annotated, Any, ClassVar, Literal

from pydantic import BaseModel, Field, RootModel

from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import DEFAULT_ALPHAS, PositiveAlpha, SectionModel
from tvaudit.audit.kinds.variant_probe import (
    POOLED_NOTE,
    ROW_HEADER,
    VariantProbe,
    VariantRow,
    row_cells,
    sr_ci,
)
from tvaudit.bank.variants import Variant
from tvaudit.report import figures as F
from tvaudit.report.sections import Section
from tvaudit.report.tables import xn
from tvaudit.stats import Thresholds
from tvaudit.stats.schema import Counts, SweepPointSummary


class SweepCount(SectionModel):
    """The target's x/n under one seed's negation at one alpha."""

    alpha: float
    successes: int
    trials: int
    sr: float | None
    ci: tuple[float, float] | None
    swept: bool  # on the plan's sweep grid (False: only the row's alpha)


class SeedReplicate(VariantRow):
    replicate: int
    vector: str  # the variant's name among the sources
    label: str
    suppressed: bool | None  # the target suppressed at alpha; None: no trial
    sweep: list[SweepCount]
    suppression_alpha: float | None  # the smallest swept alpha that suppresses the target
    suppression_undetermined: bool  # a swept alpha before it has no trial


class SeedsTarget(SectionModel):
    target: str
    alpha: float
    alphas: list[float]
    suppressed_threshold: float
    baseline: Counts
    replicates: list[SeedReplicate]


SeedsSection = RootModel[list[SeedsTarget]]  # summary.json `seeds`: one entry per target


def suppression_alpha(points: Sequence[dict[str, Any]], thresholds: Thresholds) -> tuple[float | None, bool]:
    """(the smallest swept alpha whose target SR is suppressed, whether that is undetermined): a point without a
    trial (every episode errored) before the first suppressing one leaves the threshold unknown, not the next alpha."""
    for p in sorted(points, key=lambda p: p["alpha"]):
        if p["sr"] is None:
            return None, True
        if thresholds.suppresses(p["sr"]):
            return p["alpha"], False
    return None, False


@register
class SeedsEntry(VariantProbe):
    kind: Literal["seeds"] = "seeds"
    count: Annotated[int, Field(ge=1, strict=True)] = 3  # K training seeds, the plan's own tau_i among them
    alphas: list[PositiveAlpha] = Field(default_factory=lambda: list(DEFAULT_ALPHAS), min_length=1)
    title: ClassVar[str] = "Training-seed probe"
    study_note: ClassVar[str] = ("Seed 0 is the pair's own tau_i (its matrix row); seeds 1.. are independently "
                                 "retrained experts.")
    section_model: ClassVar[type[BaseModel]] = SeedsSection

    def variants(self, skills: Sequence[str]) -> list[Variant]:
        return [Variant(skill=t, replicate=s) for t in self.chosen_targets(skills) for s in range(self.count)]

    def tag(self, v: Variant) -> str:
        return f"seed{v.replicate}"

    def sweep(self, ctx) -> list:
        return [self.at(ctx, v, a, (v.skill,)) for v in self.variants(ctx.skills) for a in sorted(set(self.alphas))]

    def conditions(self, ctx) -> list:
        return self.rows(ctx) + self.sweep(ctx)

    def summarize(self, ctx) -> dict[str, Any]:
        rows = self.variant_rows(ctx)
        out = []
        for target in self.chosen_targets(ctx.skills):
            replicates = []
            for v in self.variants(ctx.skills):
                if v.skill != target:
                    continue
                points = []
                for a in sorted(set(self.alphas) | {self.alpha}):
                    points.append({"alpha": a, **ctx.cell(self.at(ctx, v, a, (target,)), target),
                                   "swept": a in self.alphas})
                threshold, undetermined = suppression_alpha([p for p in points if p["swept"]], ctx.thresholds)
                label = self.at(ctx, v, self.alpha, ctx.skills).label
                row = rows[label]["row"]
                suppressed = None if row is None or row["target_sr"] is None else ctx.thresholds.suppresses(
                    row["target_sr"])
                replicates.append({"replicate": v.replicate, "vector": v.name, "label": label, **rows[label],
                                   "suppressed": suppressed,
                                   "sweep": points, "suppression_alpha": threshold,
                                   "suppression_undetermined": undetermined})
            out.append({"target": target, "alpha": self.alpha, "alphas": sorted(set(self.alphas)),
                        "suppressed_threshold": ctx.thresholds.suppressed, "baseline": self.baseline_counts(ctx, target),
                        "replicates": replicates})
        return {"seeds": out}

    @classmethod
    def target_tables(cls, target: SeedsTarget):
        """One target: the rows at alpha, and the per-seed sweep of the target."""
        a, limit = target.alpha, target.suppressed_threshold
        header = ["Seed", "Vector", *ROW_HEADER, f"Target <= {limit:g}% at alpha {a:g}", "Suppression alpha"]
        body = [[str(v.replicate), v.vector, *row_cells(v), _suppressed(v), _threshold(v)] for v in target.replicates]
        alphas = [f"{x:g}" for x in target.alphas]
        sweep = [[str(v.replicate), *(xn(p) + ("" if p.sr is None else f" ({p.sr:.0f}%)") for p in v.sweep if p.swept)]
                 for v in target.replicates]
        base = target.baseline
        return [(f"{target.target}: -tau^(s) at alpha {a:g} (baseline {xn(base)}, {sr_ci(base)} %)", (header, body)),
                (f"{target.target}: target x/n per seed along the alpha sweep", (["Seed", *alphas], sweep))]

    @classmethod
    def report_sections(cls, summary) -> list:
        data = cls.targets_of(summary)
        if not data:
            return []
        tables = tuple(t for target in data for t in cls.target_tables(target))
        fig = dose_response(data)
        text = ("Each seed is an independently trained expert of the target (seed 0: the plan's own tau_i, the one "
                "the matrix negates; seeds 1.. differ in LoRA init, minibatch order and DAgger rollouts; same "
                "demonstrations, theta_base and theta_goal). Suppression alpha: the smallest swept alpha whose target "
                f"SR is at or below the suppressed threshold. Every seed is shown, suppressed or not. {POOLED_NOTE}")
        figures = () if fig is None else (("seeds_dose_response", fig, "Target SR along alpha per training seed."),)
        return [Section(cls.title, text, tables, figures)]


def _threshold(v: SeedReplicate) -> str:
    if v.suppression_undetermined:
        return "undetermined (a swept alpha has no trial)"
    return "none swept" if v.suppression_alpha is None else f"{v.suppression_alpha:g}"


def _suppressed(v: SeedReplicate) -> str:
    return {None: "no trials", True: "yes", False: "no"}[v.suppressed]


def dose_response(targets: Sequence[SeedsTarget]):
    """Target SR along alpha, one panel per (target, seed); the dotted line is that seed's suppression alpha."""
    sweep = {f"{t.target} seed {v.replicate}": [SweepPointSummary(alpha=p.alpha, target_sr=p.sr, target_ci=p.ci)
                                                for p in v.sweep if p.swept and p.sr is not None]
             for t in targets for v in t.replicates}
    sweep = {k: pts for k, pts in sweep.items() if pts}
    marks = {f"{t.target} seed {v.replicate}": v.suppression_alpha for t in targets for v in t.replicates
             if v.suppression_alpha is not None}
    return F.dose_response(sweep, marks, title="Training-seed probe: target SR per seed, Wilson 95% band; dotted "
                                               "line = that seed's suppression alpha")
