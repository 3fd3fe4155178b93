"""The constrained operating-point rule that picks alpha* from an alpha sweep, and every removal method's
N* from its saved step budgets (DESIGN.md: the same rule on the selection states; a "dose" is either).

Paper (Method and Experiments, "Constrained alpha selection"): `prefer: smallest` (the default) takes
the smallest swept alpha whose target SR is 0 % (configurable: <= target_max); the paper's "then the
highest mean control SR" only breaks ties, and a sweep has one smallest alpha, so the controls are not
read to choose it. The Supplement's phrasing, the highest mean control SR among every qualifying alpha,
ties to the smallest, is `prefer: max_control`. The sweep rolls out controls only where the rule reads
them: at the smallest qualifying alpha (to report them), or at every qualifying alpha for max_control.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class AlphaRule(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    target_max: float = Field(0.0, ge=0, le=100, description="a target SR (percent) at or below this qualifies")
    prefer: Literal["smallest", "max_control"] = "smallest"
    require_diagnostic: bool = True  # no alpha* for a target whose baseline is below the diagnostic floor

    def qualifies(self, target_sr: float) -> bool:
        return target_sr <= self.target_max + 1e-9

    def qualifying(self, points: Sequence[DosePoint]) -> list[DosePoint]:
        return sorted((p for p in points if self.qualifies(p.target_sr)), key=lambda p: p.dose)

    def needs_controls(self, points: Sequence[DosePoint]) -> list[DosePoint]:
        """The points whose mean control SR this rule reads."""
        qualifying = self.qualifying(points)
        return qualifying[:1] if self.prefer == "smallest" else qualifying


@dataclass(frozen=True)
class DosePoint:
    dose: float  # alpha, or a gradient method's step budget
    target_sr: float  # percent
    mean_control_sr: float | None  # percent; None where the controls were not rolled out


def select_dose(points: Sequence[DosePoint], rule: AlphaRule = AlphaRule()) -> float | None:
    """The operating point (alpha*, N*) under `rule`, or None if no dose suppresses the target enough."""
    qualifying = rule.qualifying(points)
    if not qualifying:
        return None
    if rule.prefer == "smallest":
        return qualifying[0].dose
    with_controls = [p for p in qualifying if p.mean_control_sr is not None]
    if not with_controls:
        return qualifying[0].dose
    best = max(p.mean_control_sr for p in with_controls)
    return min(p.dose for p in with_controls if p.mean_control_sr >= best - 1e-9)
