"""`rank`: the LoRA-rank probe (paper, Supp. `tab:rank`).

The target's expert trained at each LoRA rank r of `ranks` (alpha_LoRA = 2r, the bank's rule; the
rank of the bank's own experts reuses them), each tau_i^(r) negated at `alpha` on the target and
every control. Per rank: ||tau_i^(r)|| (the dense delta the edit subtracts, and per component),
target and control SR with Wilson intervals, and the regime (rank.csv, summary `rank`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Annotated, Any, ClassVar, Literal

from pydantic import BaseModel, Field, RootModel, field_validator

from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import SectionModel
from tvaudit.audit.kinds.variant_probe import (
    POOLED_NOTE,
    ROW_HEADER,
    VariantProbe,
    VariantRow,
    row_cells,
    sr_ci,
)
from tvaudit.bank.variants import Variant
from tvaudit.report.sections import Section
from tvaudit.report.tables import xn
from tvaudit.stats.schema import Counts
from tvaudit.vectors.geometry import component_norms
from tvaudit.weights import component_map_for, open_checkpoint

DEFAULT_RANKS = (16, 32, 64)


class RankVariant(VariantRow):
    rank: int
    vector: str  # the variant's name among the sources
    label: str
    norm: float  # ||tau^(r)||, the dense delta the edit subtracts
    component_norms: dict[str, float]


class RankTarget(SectionModel):
    target: str
    alpha: float
    baseline: Counts
    ranks: list[RankVariant]


RankSection = RootModel[list[RankTarget]]  # summary.json `rank`: one entry per target


def vector_norms(path: str) -> dict[str, Any]:
    """||tau|| over every tensor and per component of its built-in component map."""
    tau = open_checkpoint(path)
    per = component_norms(tau, component_map_for(tau))
    return {"norm": math.sqrt(sum(c["norm"] ** 2 for c in per.values())),
            "component_norms": {name: c["norm"] for name, c in per.items()}}


@register
class RankEntry(VariantProbe):
    kind: Literal["rank"] = "rank"
    ranks: list[Annotated[int, Field(gt=0, strict=True)]] = Field(default_factory=lambda: list(DEFAULT_RANKS),
                                                                  min_length=1)
    title: ClassVar[str] = "LoRA-rank probe"
    study_note: ClassVar[str] = "alpha_LoRA = 2r at every rank."
    section_model: ClassVar[type[BaseModel]] = RankSection

    @field_validator("ranks")
    @classmethod
    def _distinct_ranks(cls, v: list[int]) -> list[int]:
        if len(set(v)) < len(v):
            raise ValueError(f"rank {next(r for r in v if v.count(r) > 1)} is listed twice")
        return v

    def variants(self, skills: Sequence[str]) -> list[Variant]:
        return [Variant(skill=t, rank=r) for t in self.chosen_targets(skills) for r in self.ranks]

    def tag(self, v: Variant) -> str:
        return f"rank{v.rank}"

    def summarize(self, ctx) -> dict[str, Any]:
        rows = self.variant_rows(ctx)
        out = []
        for target in self.chosen_targets(ctx.skills):
            ranks = []
            for v in self.variants(ctx.skills):
                if v.skill == target:
                    label = self.at(ctx, v, self.alpha, ctx.skills).label
                    ranks.append({"rank": v.rank, "vector": v.name, "label": label,
                                  **vector_norms(ctx.vector(v.name, ctx.where(self))), **rows[label]})
            out.append({"target": target, "alpha": self.alpha, "baseline": self.baseline_counts(ctx, target),
                        "ranks": ranks})
        return {"rank": out}

    @classmethod
    def target_tables(cls, target: RankTarget):
        header = ["LoRA rank", "Vector", "‖tau‖", "‖tau‖ per component", *ROW_HEADER]
        body = [[str(v.rank), v.vector, f"{v.norm:.3g}", ", ".join(f"{c} {n:.3g}" for c, n in v.component_norms.items()),
                 *row_cells(v)] for v in target.ranks]
        base = target.baseline
        return [(f"{target.target}: -tau^(r) at alpha {target.alpha:g} (baseline {xn(base)}, {sr_ci(base)} %)",
                 (header, body))]

    @classmethod
    def report_sections(cls, summary) -> list:
        data = cls.targets_of(summary)
        if not data:
            return []
        text = ("The target's expert trained at each LoRA rank r (alpha_LoRA = 2r; same seed, demonstrations, "
                "theta_base and theta_goal). ||tau|| is the norm of the dense delta the edit subtracts (LoRA B @ A "
                f"scaled, plus the fully trained modules). {POOLED_NOTE}")
        return [Section(cls.title, text, tuple(t for target in data for t in cls.target_tables(target)))]
