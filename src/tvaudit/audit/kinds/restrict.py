"""`restrict`: a target's negation restricted to components and / or a depth band, optionally
rescaled to a norm relative to the full tau (norm-matched ablations)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import Planned, PositiveAlpha, TargetProbe, alpha_label


class RestrictVariant(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    components: list[str] | None = None
    layers: str | None = None
    rel_norm: PositiveAlpha | None = None  # ||delta|| = rel_norm * ||tau_i||: norm-matched ablations

    def tag(self) -> str:
        tag = ",".join(self.components or []) + (f"|L{self.layers}" if self.layers else "") + \
            (f"|x{alpha_label(self.rel_norm)}" if self.rel_norm else "")
        return tag or "all"


@register
class RestrictEntry(TargetProbe):
    kind: Literal["restrict"] = "restrict"
    alpha: PositiveAlpha = 1.0
    variants: list[RestrictVariant] = Field(min_length=1)

    def probes(self, ctx) -> list[Planned]:
        out = []
        for i, v in enumerate(self.variants):
            extra = {f: getattr(v, f) for f in ("components", "layers", "rel_norm") if getattr(v, f) is not None}
            out.append(Planned(f"neg_{self.target}@a{alpha_label(self.alpha)}[{v.tag()}]", self.target,
                               ctx.negate([self.target], ctx.where(self, "variants", i), self.alpha, **extra),
                               self.evaluated(ctx), ctx.selection, self.kind))
        return out
