"""`edit`: any edit spec of tvaudit.vectors, its vectors named `tau:<skill>` and theta_base `base`."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field

from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import Planned, ProbeEntry, SkillRef


def _refs(value: Any, loc: tuple) -> list[SkillRef]:
    if isinstance(value, str) and value.startswith("tau:"):
        return [(loc, value[4:])]
    if isinstance(value, list):
        return [r for i, v in enumerate(value) for r in _refs(v, (*loc, i))]
    if isinstance(value, dict):
        return [r for k, v in value.items() for r in _refs(v, (*loc, k))]
    return []


@register
class EditEntry(ProbeEntry):
    kind: Literal["edit"] = "edit"
    label: str = Field(min_length=1)
    target: str | None = None
    spec: dict[str, Any]
    evaluate: list[str] | None = None

    def referenced_skills(self) -> list[SkillRef]:
        target = [(("target",), self.target)] if self.target else []
        return target + _refs(self.spec, ("spec",)) + super().referenced_skills()

    def edited_skills(self, skills) -> list[str]:
        return [s for _, s in _refs(self.spec, ("spec",))]

    def probes(self, ctx) -> list[Planned]:
        return [Planned(self.label, self.target, ctx.spec(self.spec, ctx.where(self, "spec")), self.evaluated(ctx),
                        ctx.selection, self.kind)]
