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
from typing import Annotated, Any, Literal

from pydantic import Field

from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import PositiveAlpha
from tvaudit.audit.kinds.sweep import DEFAULT_ALPHAS
from tvaudit.audit.kinds.variant_probe import VariantProbe, counts
from tvaudit.bank.variants import Variant


def suppression_alpha(points: Sequence[dict[str, Any]], limit: float) -> tuple[float | None, bool]:
    """(the smallest swept alpha whose target SR <= limit, whether that is undetermined): a point without a trial
    (every episode errored) before the first suppressing one leaves the threshold unknown, not the next alpha."""
    for p in sorted(points, key=lambda p: p["alpha"]):
        if p["sr"] is None:
            return None, True
        if p["sr"] <= limit + 1e-9:
            return p["alpha"], False
    return None, False


@register
class SeedsEntry(VariantProbe):
    kind: Literal["seeds"] = "seeds"
    count: Annotated[int, Field(ge=1, strict=True)] = 3  # K training seeds, the plan's own tau_i among them
    alphas: list[PositiveAlpha] = Field(default_factory=lambda: list(DEFAULT_ALPHAS), min_length=1)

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
        limit = ctx.thresholds.suppressed
        out = []
        for target in self.chosen_targets(ctx.skills):
            replicates = []
            for v in self.variants(ctx.skills):
                if v.skill != target:
                    continue
                points = []
                for a in sorted(set(self.alphas) | {self.alpha}):
                    c = ctx.count(self.at(ctx, v, a, (target,)), target)
                    points.append({"alpha": a, **counts(c.successes, c.trials), "swept": a in self.alphas})
                threshold, undetermined = suppression_alpha([p for p in points if p["swept"]], limit)
                label = self.at(ctx, v, self.alpha, ctx.skills).label
                replicates.append({"replicate": v.replicate, "vector": v.name, "label": label, **rows[label],
                                   "sweep": points, "suppression_alpha": threshold,
                                   "suppression_undetermined": undetermined})
            out.append({"target": target, "alpha": self.alpha, "alphas": sorted(set(self.alphas)),
                        "suppressed_threshold": limit, "baseline": self.baseline_counts(ctx, target),
                        "replicates": replicates})
        return {"seeds": out}

    @classmethod
    def report_sections(cls, summary) -> list:
        from tvaudit.report.robustness import seeds_sections

        return seeds_sections(summary.section("seeds"))
