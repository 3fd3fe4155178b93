"""`random`: a seeded random direction on tau's support, norm-matched to tau (globally or per
tensor): is suppression specific to the negated direction?"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import Planned, PositiveAlpha, Seeds, TargetProbe, alpha_label


@register
class RandomEntry(TargetProbe):
    kind: Literal["random"] = "random"
    seeds: Seeds = Field(default_factory=lambda: [0])
    alpha: PositiveAlpha = 1.0
    match: Literal["global", "per_tensor"] = "global"

    def probes(self, ctx) -> list[Planned]:
        where = ctx.where(self)
        return [Planned(f"random_{self.target}@a{alpha_label(self.alpha)}_seed{s}", self.target,
                        ctx.spec({"op": "random", "vector": f"tau:{self.target}", "seed": s, "alpha": self.alpha,
                                  "match": self.match}, where), self.evaluated(ctx), ctx.selection, self.kind)
                for s in self.seeds]
