"""`sequential`: negate one task vector after another (each step its own alpha)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import Planned, PositiveAlpha, ProbeEntry, SkillRef, alpha_label


class SequentialStep(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    skill: str
    alpha: PositiveAlpha = 1.0


@register
class SequentialEntry(ProbeEntry):
    kind: Literal["sequential"] = "sequential"
    steps: list[SequentialStep] = Field(min_length=2)
    evaluate: list[str] | None = None

    def referenced_skills(self) -> list[SkillRef]:
        return [(("steps", i, "skill"), s.skill) for i, s in enumerate(self.steps)] + super().referenced_skills()

    def edited_skills(self, skills) -> list[str]:
        return [s.skill for s in self.steps]

    def probes(self, ctx) -> list[Planned]:
        where = ctx.where(self)
        spec = ctx.spec({"op": "sequential_negate",
                         "steps": [{"vector": f"tau:{s.skill}", "alpha": s.alpha} for s in self.steps]}, where)
        label = "seq_" + "+".join(f"{s.skill}@a{alpha_label(s.alpha)}" for s in self.steps)
        return [Planned(label, None, spec, self.evaluated(ctx), ctx.selection, self.kind)]
