"""`heldout`: each target's alpha* (from the sweep, or given) re-evaluated on the held-out init
indices 20.. with the full control panel, beside the no-edit baseline on the same states
(heldout.csv, summary `heldout`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import ClassVar, Literal

from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import Entry, Planned, PositiveAlpha, SkillRef, Trials, named_skills, neg_label
from tvaudit.stats import summarize

HELDOUT_TABLE = "heldout.csv"


@register
class HeldoutEntry(Entry):
    kind: Literal["heldout"] = "heldout"
    targets: list[str] | None = None  # default: every target the sweep gave an alpha*
    alphas: dict[str, PositiveAlpha] | None = None  # explicit alpha* per target (no sweep needed)
    trials: Trials | None = None  # default: the plan's heldout_trials
    unique: ClassVar[bool] = True

    def referenced_skills(self) -> list[SkillRef]:
        return named_skills("targets", self.targets) + [(("alphas", s), s) for s in self.alphas or {}]

    def edited_skills(self, skills: Sequence[str]) -> list[str]:
        return list(self.targets or []) + list(self.alphas or {})

    def check_plan(self, plan) -> None:
        if self.alphas is None and plan.first("sweep") is None:
            raise ValueError("a `heldout` entry needs a `sweep` entry (for alpha*) or explicit `alphas:`")

    def stars(self, ctx) -> dict[str, float] | None:
        """The alpha per target: the sweep's alpha* (once final), then the explicit `alphas`."""
        sweep = ctx.entry("sweep")
        stars = {} if sweep is None else sweep.alpha_star(ctx)
        if stars is None:
            return None
        return {**stars, **(self.alphas or {})}

    def indices(self, ctx) -> tuple[int, ...]:
        return ctx.heldout(self.trials)

    def rows(self, ctx) -> list[Planned]:
        stars = self.stars(ctx)
        if stars is None:
            return []
        targets = self.targets if self.targets is not None else [t for t in ctx.skills if t in stars]
        return [Planned(f"heldout_{neg_label(t, stars[t])}", t, ctx.negate([t], ctx.where(self), stars[t]), ctx.skills,
                        self.indices(ctx), self.kind) for t in targets if t in stars]

    def conditions(self, ctx) -> list[Planned]:
        rows = self.rows(ctx)
        return [ctx.baseline(self.indices(ctx)), *rows] if rows else []

    def tables(self, ctx) -> list[tuple[str, Planned]]:
        return [(HELDOUT_TABLE, p) for p in self.rows(ctx)]

    def summarize(self, ctx) -> dict:
        rows = self.rows(ctx)
        cells = [c for p in rows for c in ctx.cells(p)]
        out: dict = {"alpha_star": dict(self.alphas or {})}
        if not cells:
            return out
        s = summarize(ctx.cells(ctx.baseline(self.indices(ctx))) + cells, thresholds=ctx.thresholds,
                      seed=ctx.plan.seeds[0])
        return {**out, "heldout": [r.model_dump() for r in s.rows],
                "heldout_baseline": {t: b.model_dump() for t, b in s.baseline.items()},
                "heldout_init_indices": list(self.indices(ctx))}
