"""`edit`: any edit spec of tvaudit.vectors, its vectors named `tau:<skill>` and theta_base `base`."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import field_validator

from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import Label, Planned, ProbeEntry, SkillRef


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
    label: Label
    target: str | None = None
    spec: dict[str, Any]
    evaluate: list[str] | None = None

    @field_validator("spec")
    @classmethod
    def _edits_the_plans_goal(cls, spec: dict[str, Any]) -> dict[str, Any]:
        # the audit applies the spec to its resident theta_goal: a `goal:` of the spec's own would be recorded
        # as the edit's input without being used
        if spec.get("goal") is not None:
            raise ValueError("`goal` names another theta_goal, but an audit edits the plan's own (its "
                             "`checkpoints:` or bank): remove it from the spec")
        return spec

    def referenced_skills(self) -> list[SkillRef]:
        target = [(("target",), self.target)] if self.target else []
        return target + _refs(self.spec, ("spec",)) + super().referenced_skills()

    def edited_skills(self, skills) -> list[str]:
        return [s for _, s in _refs(self.spec, ("spec",))]

    def probes(self, ctx) -> list[Planned]:
        return [Planned(self.label, self.target, ctx.spec(self.spec, ctx.where(self, "spec")), self.evaluated(ctx),
                        ctx.selection, self.kind)]
