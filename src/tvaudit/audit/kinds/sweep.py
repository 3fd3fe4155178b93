"""`sweep`: each target's negation at every alpha of a grid; alpha* by the constrained
operating-point rule (audit.alpha_star). The controls are rolled out only where the rule reads
them, once every target cell of that target is stored (sweep.csv, summary `sweep`, `alpha_star`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import ClassVar, Literal

from pydantic import Field

from tvaudit.audit.alpha_star import AlphaRule, DosePoint, select_dose
from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import DEFAULT_ALPHAS, Entry, Planned, PositiveAlpha, SkillRef, named_skills, neg_label
from tvaudit.stats import summarize, wilson_interval
from tvaudit.stats.taxonomy import SEPARATION

SWEEP_TABLE = "sweep.csv"


@register
class SweepEntry(Entry):
    kind: Literal["sweep"] = "sweep"
    alphas: list[PositiveAlpha] = Field(default_factory=lambda: list(DEFAULT_ALPHAS), min_length=1)
    targets: list[str] | None = None  # default: every plan skill
    rule: AlphaRule = AlphaRule()
    unique: ClassVar[bool] = True

    def referenced_skills(self) -> list[SkillRef]:
        return named_skills("targets", self.targets)

    def edited_skills(self, skills: Sequence[str]) -> list[str]:
        return list(self.targets or skills)

    def _targets(self, ctx) -> list[str]:
        return list(self.targets or ctx.skills)

    def point(self, ctx, target: str, alpha: float, evaluate: tuple[str, ...]) -> Planned:
        return Planned(neg_label(target, alpha), target, ctx.negate([target], ctx.where(self), alpha), evaluate,
                       ctx.selection, self.kind)

    def _targets_stored(self, ctx, target: str) -> bool:
        return ctx.complete(ctx.baseline(ctx.selection), (target,)) and \
            all(ctx.complete(self.point(ctx, target, a, (target,))) for a in self.alphas)

    def points(self, ctx) -> dict[str, list[DosePoint]]:
        """Per target, the alphas with target trials: target SR and (where all are stored) mean control SR."""
        out: dict[str, list[DosePoint]] = {}
        for t in self._targets(ctx):
            pts = []
            for a in self.alphas:
                p = self.point(ctx, t, a, (t,))
                tsr = ctx.sr(p, t)
                if tsr is None:
                    continue
                pts.append(DosePoint(a, tsr, ctx.mean_control_sr(p, t)))
            out[t] = pts
        return out

    def _rule_applies(self, ctx, target: str) -> bool:
        """False for a target below the diagnostic floor when the rule requires a diagnostic baseline."""
        if not self.rule.require_diagnostic:
            return True
        b = ctx.sr(ctx.baseline(ctx.selection), target)
        return b is not None and b >= ctx.thresholds.floor

    def _control_points(self, ctx) -> dict[str, list[Planned]]:
        """Per target whose target cells are all stored: the full-panel conditions the rule reads."""
        out = {}
        for t, pts in self.points(ctx).items():
            if self._targets_stored(ctx, t) and self._rule_applies(ctx, t):
                out[t] = [self.point(ctx, t, p.dose, ctx.skills) for p in self.rule.needs_controls(pts)]
        return out

    def conditions(self, ctx) -> list[Planned]:
        items = [self.point(ctx, t, a, (t,)) for t in self._targets(ctx) for a in self.alphas]
        return items + [p for ps in self._control_points(ctx).values() for p in ps]

    def alpha_star(self, ctx) -> dict[str, float] | None:
        """alpha* per target the rule applies to; None until every cell the rule reads is stored."""
        controls = self._control_points(ctx)
        out = {}
        for t, pts in self.points(ctx).items():
            if not self._targets_stored(ctx, t):
                return None
            if not self._rule_applies(ctx, t):
                continue
            if not all(ctx.complete(p) for p in controls[t]):
                return None
            a = select_dose(pts, self.rule)
            if a is not None:
                out[t] = a
        return out

    def separation_rows(self, ctx) -> list[str] | None:
        """The targets whose negation at their alpha* separates on the selection states, in suite order; None until
        alpha* is decided."""
        stars = self.alpha_star(ctx)
        if stars is None:
            return None
        base = ctx.baseline(ctx.selection)
        points = [self.point(ctx, t, a, ctx.skills) for t, a in stars.items()]
        cells = ctx.cells(base) + [c for p in points for c in ctx.cells(p)]
        sep = {r.target for r in summarize(cells, thresholds=ctx.thresholds, n_bootstrap=1).rows
               if r.regime == SEPARATION}
        return [s for s in ctx.skills if s in sep]

    def tables(self, ctx) -> list[tuple[str, Planned]]:
        return [(SWEEP_TABLE, self.point(ctx, t, p.dose, ctx.skills)) for t, pts in self.points(ctx).items()
                for p in pts]

    def summarize(self, ctx) -> dict:
        stars = self.alpha_star(ctx) or {}
        sweep = {}
        for t, pts in self.points(ctx).items():
            sweep[t] = []
            for p in pts:
                c = ctx.count(self.point(ctx, t, p.dose, (t,)), t)
                sweep[t].append({"alpha": p.dose, "target_sr": p.target_sr,
                                 "target_ci": list(wilson_interval(c.successes, c.trials)),
                                 "target_successes": c.successes, "target_trials": c.trials,
                                 "mean_control_sr": p.mean_control_sr, "selected": stars.get(t) == p.dose})
        return {"alpha_star": stars, "alpha_rule": self.rule.model_dump(), "sweep": sweep}
