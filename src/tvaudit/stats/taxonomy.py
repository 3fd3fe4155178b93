"""The regime taxonomy: separation / resistant / global collapse, with a diagnostic floor."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass

from tvaudit.errors import TvauditError

SEPARATION = "separation"
RESISTANT = "resistant"
GLOBAL_COLLAPSE = "global_collapse"
NON_DIAGNOSTIC = "non_diagnostic"
REGIMES = (SEPARATION, RESISTANT, GLOBAL_COLLAPSE, NON_DIAGNOSTIC)


@dataclass(frozen=True)
class Thresholds:
    """Percent thresholds; the defaults are the paper's, fixed before analysis."""

    suppressed: float = 20.0  # target suppressed iff SR_ii <= this
    separation: float = 40.0  # separation iff suppressed and raw mean control >= this
    floor: float = 50.0  # a target whose baseline is below this cannot show suppression

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not 0.0 <= value <= 100.0:
                raise TvauditError(f"threshold `{name}` must be a percent in [0, 100], got {value}")

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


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
    if target_sr > thresholds.suppressed:
        return RESISTANT
    if raw_mean_control is None:
        return None
    return SEPARATION if raw_mean_control >= thresholds.separation else GLOBAL_COLLAPSE


def regime_counts(regimes: Iterable[str | None]) -> dict[str, int]:
    """regime -> number of rows, every regime present (rows with no regime are not counted)."""
    counts = dict.fromkeys(REGIMES, 0)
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
            t = Thresholds(**{**thresholds.as_dict(), varied: float(value)})
            counts = regime_counts(classify(ts, mc, b, t) for ts, mc, b in rows)
            table.append({"varied": varied, "suppressed": t.suppressed, "separation": t.separation, "counts": counts})
    return table
