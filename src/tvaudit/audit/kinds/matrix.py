"""`matrix`: theta_goal - alpha * tau_i for every target i, on its target and every control
(cells.csv, with the baseline row): the paper's target x control matrix. Where the plan has a
theta_base (a bank, or `checkpoints: {base: ...}`), theta_base itself is rolled out on every skill
too (the `theta_base` row of cells.csv): b_base(i) beside each row says whether the base already
performs the target, which subtracting tau_i cannot remove."""

from __future__ import annotations

from collections.abc import Sequence
from typing import ClassVar, Literal

from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import Entry, Planned, PositiveAlpha, SkillRef, named_skills, neg_label
from tvaudit.rundir import CELLS
from tvaudit.stats import THETA_BASE, summarize
from tvaudit.stats.taxonomy import SEPARATION


@register
class MatrixEntry(Entry):
    kind: Literal["matrix"] = "matrix"
    alpha: PositiveAlpha = 1.0
    targets: list[str] | None = None  # default: every plan skill
    base: bool = True  # roll out theta_base on every skill (b_base), when the plan has one
    unique: ClassVar[bool] = True

    def referenced_skills(self) -> list[SkillRef]:
        return named_skills("targets", self.targets)

    def edited_skills(self, skills: Sequence[str]) -> list[str]:
        return list(self.targets or skills)

    def rows(self, ctx) -> list[Planned]:
        where = ctx.where(self)
        return [Planned(neg_label(t), t, ctx.negate([t], where, self.alpha), ctx.skills, ctx.selection, self.kind)
                for t in (self.targets or ctx.skills)]

    def theta_base(self, ctx) -> list[Planned]:
        """theta_base on every skill at the selection states ([] without one, or with `base: false`)."""
        if not self.base or ctx.sources.base is None:
            return []
        spec = ctx.spec({"op": "replace", "checkpoint": "base"}, ctx.where(self, "base"))
        return [Planned(THETA_BASE, None, spec, ctx.skills, ctx.selection, self.kind)]

    def conditions(self, ctx) -> list[Planned]:
        return self.rows(ctx) + self.theta_base(ctx)

    def tables(self, ctx) -> list[tuple[str, Planned]]:
        return [(CELLS, p) for p in self.conditions(ctx)]

    def separation_rows(self, ctx) -> list[str] | None:
        """The targets whose row separates, in suite order; None until the matrix is complete."""
        rows, base = self.rows(ctx), ctx.baseline(ctx.selection)
        if not all(ctx.complete(p) for p in (base, *rows)):
            return None
        cells = ctx.cells(base) + [c for p in rows for c in ctx.cells(p)]
        sep = {r.target for r in summarize(cells, thresholds=ctx.thresholds, n_bootstrap=1).rows
               if r.regime == SEPARATION}
        return [s for s in ctx.skills if s in sep]
