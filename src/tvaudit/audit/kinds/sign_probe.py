"""`sign_probe`: -tau vs +tau of one target at the same norm (the paper's direction probe)."""

from __future__ import annotations

from typing import Literal

from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import Planned, PositiveAlpha, TargetProbe, alpha_label


@register
class SignProbeEntry(TargetProbe):
    kind: Literal["sign_probe"] = "sign_probe"
    alpha: PositiveAlpha = 1.0

    def probes(self, ctx) -> list[Planned]:
        where, a, ev = ctx.where(self), alpha_label(self.alpha), self.evaluated(ctx)
        return [Planned(f"sign_neg_{self.target}@a{a}", self.target, ctx.negate([self.target], where, self.alpha), ev,
                        ctx.selection, self.kind),
                Planned(f"sign_add_{self.target}@a{a}", self.target,
                        ctx.spec({"op": "add", "vectors": [f"tau:{self.target}"], "alpha": self.alpha}, where), ev,
                        ctx.selection, self.kind)]
