"""`project`: multi-skill negation with projections: the targets made orthogonal to span(retain)
(`retain_orthogonal`) or to each other (`mutual_orthogonal`), then subtracted."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import Planned, PositiveAlpha, ProbeEntry, SkillRef, alpha_label, named_skills


@register
class ProjectEntry(ProbeEntry):
    kind: Literal["project"] = "project"
    targets: list[str] = Field(min_length=1)
    mode: Literal["retain_orthogonal", "mutual_orthogonal"]
    retain: list[str] | None = None  # retain_orthogonal: default every other plan skill
    alphas: list[PositiveAlpha] = Field(default_factory=lambda: [0.5, 1.0], min_length=1)
    evaluate: list[str] | None = None

    def referenced_skills(self) -> list[SkillRef]:
        return named_skills("targets", self.targets) + named_skills("retain", self.retain) + super().referenced_skills()

    def edited_skills(self, skills) -> list[str]:
        return list(self.targets) + list(self.retain or [])

    def probes(self, ctx) -> list[Planned]:
        out = []
        for a in self.alphas:
            data = {"op": "project", "mode": self.mode, "alpha": a, "vectors": [f"tau:{s}" for s in self.targets]}
            if self.mode == "retain_orthogonal":
                retain = self.retain if self.retain is not None else [s for s in ctx.skills if s not in self.targets]
                data["retain"] = [f"tau:{s}" for s in retain]
            label = f"project_{self.mode}_{'+'.join(self.targets)}@a{alpha_label(a)}"
            out.append(Planned(label, None, ctx.spec(data, ctx.where(self)), self.evaluated(ctx), ctx.selection,
                               self.kind))
        return out
