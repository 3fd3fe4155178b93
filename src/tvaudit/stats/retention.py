"""Per-row control metrics (DESIGN.md "Metric definitions"); rates in percent.

A row is one edit: SR_ij for its target i and controls j != i, against the
no-edit baselines b_j.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass


def relative_drop(sr: float, baseline_sr: float) -> float | None:
    """e_ij = 1 - SR_ij / b_j as a fraction (the paper's effect table); None when b_j = 0."""
    if baseline_sr == 0:
        return None
    return 1.0 - sr / baseline_sr


@dataclass(frozen=True)
class ControlMetrics:
    """How an edit treats the skills it does not target."""

    controls: tuple[str, ...]
    raw_mean_control: float | None  # mean SR_ij over controls
    normalized_retention: float | None  # CR_i: mean SR_ij / b_j (percent, uncapped)
    excluded_controls: tuple[str, ...]  # controls with b_j = 0, left out of CR_i and WCR_i
    worst_control: float | None  # min SR_ij
    worst_control_task: str | None
    wcr: float | None  # min SR_ij / b_j (percent)


def control_metrics(
    sr: Mapping[str, float], baseline_sr: Mapping[str, float], controls: Sequence[str]
) -> ControlMetrics:
    """Raw mean, normalized retention, worst control and WCR over `controls` (in table order)."""
    controls = tuple(controls)
    if not controls:
        return ControlMetrics((), None, None, (), None, None, None)
    raw = [sr[j] for j in controls]
    kept = [j for j in controls if baseline_sr[j] > 0]
    ratios = [100.0 * sr[j] / baseline_sr[j] for j in kept]
    worst = min(controls, key=lambda j: sr[j])  # min() keeps the first on ties: table order
    return ControlMetrics(
        controls=controls,
        raw_mean_control=sum(raw) / len(raw),
        normalized_retention=sum(ratios) / len(ratios) if ratios else None,
        excluded_controls=tuple(j for j in controls if baseline_sr[j] == 0),
        worst_control=sr[worst],
        worst_control_task=worst,
        wcr=min(ratios) if ratios else None,
    )


def target_effect(target_sr: float, target_baseline_sr: float) -> float:
    """TE_i = b_i - SR_ii (points)."""
    return target_baseline_sr - target_sr


def selectivity(
    target_sr: float, target_baseline_sr: float, sr: Mapping[str, float], baseline_sr: Mapping[str, float],
    controls: Sequence[str],
) -> float | None:
    """Sel_i = TE_i - mean_{j != i}(b_j - SR_ij) (points): target drop minus mean control drop."""
    if not controls:
        return None
    control_drop = sum(baseline_sr[j] - sr[j] for j in controls) / len(controls)
    return target_effect(target_sr, target_baseline_sr) - control_drop
