"""`collapse_k`: cumulative multi-skill negation theta_goal - alpha_single / sqrt(k) * sum of the
first k tau_i (default: the matrix's separation rows in suite order), on every skill (probes.csv,
summary `collapse_k`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import ClassVar, Literal

from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import PROBES_TABLE, Entry, Planned, PositiveAlpha, SkillRef, Trials, named_skills


def _mean(values: Sequence[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return sum(vals) / len(vals) if vals else None


@register
class CollapseKEntry(Entry):
    kind: Literal["collapse_k"] = "collapse_k"
    skills: list[str] | None = None  # default: the matrix's separation rows, in suite order
    alpha_single: PositiveAlpha = 1.0
    max_k: Trials | None = None
    unique: ClassVar[bool] = True

    def referenced_skills(self) -> list[SkillRef]:
        return named_skills("skills", self.skills)

    def edited_skills(self, skills: Sequence[str]) -> list[str]:
        return list(self.skills or [])

    def check_plan(self, plan) -> None:
        if self.skills is None and plan.first("matrix") is None:
            raise ValueError("a `collapse_k` entry without `skills:` needs a `matrix` entry (its separation rows)")

    def sets(self, ctx) -> list[list[str]]:
        """The negated sets k = 1..max_k (none until the matrix that chooses them is complete)."""
        order = list(self.skills) if self.skills is not None else ctx.entry("matrix").separation_rows(ctx)
        if order is None:
            return []
        k_max = min(len(order), self.max_k or len(order))
        return [order[:k] for k in range(1, k_max + 1)]

    def _planned(self, ctx, members: list[str]) -> Planned:
        return Planned(f"collapse_k{len(members)}_{'+'.join(members)}", members[0] if len(members) == 1 else None,
                       ctx.negate(members, ctx.where(self), alpha_single=self.alpha_single), ctx.skills,
                       ctx.selection, self.kind)

    def conditions(self, ctx) -> list[Planned]:
        return [self._planned(ctx, m) for m in self.sets(ctx)]

    def tables(self, ctx) -> list[tuple[str, Planned]]:
        return [(PROBES_TABLE, p) for p in self.conditions(ctx)]

    def summarize(self, ctx) -> dict:
        rows = []
        for members in self.sets(ctx):
            p = self._planned(ctx, members)
            rows.append({"k": len(members), "set": members, "alpha": p.spec.effective_alpha, "label": p.label,
                         "target_sr": _mean([ctx.sr(p, m) for m in members]),
                         "control_sr": _mean([ctx.sr(p, c) for c in ctx.skills if c not in members])})
        return {"collapse_k": rows}
