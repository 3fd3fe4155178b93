"""`compose`: goal- or base-anchored composition of several task vectors (mean, sum, TIES, DARE)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field

from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import Planned, PositiveAlpha, ProbeEntry, SkillRef, alpha_label, named_skills


@register
class ComposeEntry(ProbeEntry):
    kind: Literal["compose"] = "compose"
    skills: list[str] = Field(min_length=1)
    anchor: Literal["goal", "base"] = "goal"
    method: Literal["mean", "sum", "ties", "dare"] = "mean"
    alpha: PositiveAlpha = 1.0
    density: float = Field(0.3, gt=0, le=1)  # TIES
    drop: float = Field(0.9, ge=0, lt=1)  # DARE
    seed: int = 0  # DARE masks
    evaluate: list[str] | None = None

    def referenced_skills(self) -> list[SkillRef]:
        return named_skills("skills", self.skills) + super().referenced_skills()

    def edited_skills(self, skills) -> list[str]:
        return list(self.skills)

    def probes(self, ctx) -> list[Planned]:
        data: dict[str, Any] = {"vectors": [f"tau:{s}" for s in self.skills], "anchor": self.anchor, "alpha": self.alpha}
        if self.anchor == "base":
            data["base"] = "base"
        if self.method in ("mean", "sum"):
            data.update(op="compose", how=self.method)
        elif self.method == "ties":
            data.update(op="ties", density=self.density)
        else:
            data.update(op="dare", drop=self.drop, seed=self.seed)
        label = f"compose_{self.anchor}_{self.method}_{'+'.join(self.skills)}@a{alpha_label(self.alpha)}"
        return [Planned(label, None, ctx.spec(data, ctx.where(self)), self.evaluated(ctx), ctx.selection, self.kind)]
