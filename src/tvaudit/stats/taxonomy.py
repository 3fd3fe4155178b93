"""The regime taxonomy: separation / resistant / global collapse, with a diagnostic floor.

`Thresholds` is the one thresholds model (plans, `tvaudit summarize` and every summary use it)
and `REGIMES` the one definition of each regime: its name in summary.json, its label, and the
colour and marker shape that tables, figures, the HTML page and the CLI all draw it with.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, ValidationInfo, field_validator, model_validator

SEPARATION = "separation"
RESISTANT = "resistant"
GLOBAL_COLLAPSE = "global_collapse"
NON_DIAGNOSTIC = "non_diagnostic"
# theta_base succeeding on a row's target at or above this (percent) flags the row: subtracting tau_i cannot
# remove what lives in theta_base, so its resistance may be the base's (the regime stays the paper's rule)
BASE_PERFORMS = 50.0


class Thresholds(BaseModel):
    """Percent thresholds; the defaults are the paper's, fixed before analysis."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    suppressed: float = 20.0  # target suppressed iff SR_ii <= this
    separation: float = 40.0  # separation iff suppressed and raw mean control >= this
    floor: float = 50.0  # a target whose baseline is below this cannot show suppression

    @field_validator("*")
    @classmethod
    def _percent(cls, v: float, info: ValidationInfo) -> float:
        if not 0.0 <= v <= 100.0:
            raise ValueError(f"threshold `{info.field_name}` must be a percent in [0, 100], got {v}")
        return v

    @model_validator(mode="after")
    def _ordered(self) -> Thresholds:
        # a suppressed target must be able to sit below a diagnosable baseline (else TE 0 reads "suppressed"), and
        # a separating row's controls must stand above its suppressed target
        for low, high in (("suppressed", "floor"), ("suppressed", "separation")):
            if not getattr(self, low) < getattr(self, high):
                raise ValueError(f"threshold `{low}` ({getattr(self, low):g}) must be below `{high}` "
                                 f"({getattr(self, high):g})")
        return self

    def suppresses(self, target_sr: float | None) -> bool:
        """Whether a target SR (percent; None: no trial) counts as suppressed: SR <= `suppressed`. A rate is
        100 x / n, correctly rounded, so it equals the threshold exactly wherever x / n does."""
        return target_sr is not None and target_sr <= self.suppressed

    def as_dict(self) -> dict[str, float]:
        return self.model_dump()


@dataclass(frozen=True)
class Regime:
    name: str  # as in summary.json
    label: str  # as people read it
    color: str  # one colour in every view; the marker keeps it apart in grey-scale print
    marker: str  # matplotlib marker: circle, square, triangle, x
    shape: str  # the marker's name, for text
    rule: str
    meaning: str


REGIMES = (
    Regime(SEPARATION, "separation", "#2a9d8f", "o", "circle", "target SR <= suppressed and raw mean control >= "
           "separation", "the edit removes the target and keeps the controls"),
    Regime(RESISTANT, "resistant", "#457b9d", "s", "square", "target SR > suppressed",
           "the edit failed; high controls say nothing about locality, so such rows stay out of locality averages"),
    Regime(GLOBAL_COLLAPSE, "global collapse", "#d62828", "^", "triangle",
           "target SR <= suppressed and raw mean control < separation", "the edit fired but is not selective"),
    Regime(NON_DIAGNOSTIC, "non-diagnostic", "#8d8d8d", "x", "grey x", "target baseline < floor",
           "the row cannot show suppression; shown, not counted"),
)
REGIME = {r.name: r for r in REGIMES}


def regime_label(name: str | None) -> str:
    return "—" if name is None else REGIME[name].label


def classify(
    target_sr: float | None, raw_mean_control: float | None, target_baseline_sr: float | None,
    thresholds: Thresholds,
) -> str | None:
    """The row's regime, or None when it cannot be decided (no target, or a suppressed
    target without controls to tell separation from collapse)."""
    if target_sr is None or target_baseline_sr is None:
        return None
    if target_baseline_sr < thresholds.floor:
        return NON_DIAGNOSTIC
    if not thresholds.suppresses(target_sr):
        return RESISTANT
    if raw_mean_control is None:
        return None
    return SEPARATION if raw_mean_control >= thresholds.separation else GLOBAL_COLLAPSE


def regime_counts(regimes: Iterable[str | None]) -> dict[str, int]:
    """regime -> number of rows, every regime present (rows with no regime are not counted)."""
    counts = {r.name: 0 for r in REGIMES}
    for r in regimes:
        if r is not None:
            counts[r] += 1
    return counts


def sensitivity_table(
    rows: Sequence[tuple[float | None, float | None, float | None]],
    thresholds: Thresholds,
    separation_grid: Sequence[float] = (30.0, 35.0, 40.0, 45.0, 50.0),
    suppressed_grid: Sequence[float] = (10.0, 15.0, 20.0, 25.0, 30.0),
) -> list[dict[str, object]]:
    """Regime counts as one threshold is swept with the other held at its value.

    `rows` are (target_sr, raw_mean_control, target_baseline_sr) per row. Each entry:
    {"varied": "separation"|"suppressed", "suppressed", "separation", "counts"}.
    """
    table: list[dict[str, object]] = []
    for varied, grid in (("separation", separation_grid), ("suppressed", suppressed_grid)):
        for value in grid:
            t = thresholds.model_copy(update={varied: float(value)})
            counts = regime_counts(classify(ts, mc, b, t) for ts, mc, b in rows)
            table.append({"varied": varied, "suppressed": t.suppressed, "separation": t.separation, "counts": counts})
    return table
