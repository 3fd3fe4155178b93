"""Success rates and Wilson 95% intervals, in percent."""

from __future__ import annotations

from statsmodels.stats.proportion import proportion_confint


def success_rate(successes: int, trials: int) -> float:
    """SR in percent (0-100)."""
    return 100.0 * successes / trials


def wilson_interval(successes: int, trials: int, level: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for successes/trials, in percent (0/20 -> [0, 16.1])."""
    lo, hi = proportion_confint(successes, trials, alpha=1.0 - level, method="wilson")
    # statsmodels returns tiny negative / >1 values from float error at the edges.
    return 100.0 * max(0.0, float(lo)), 100.0 * min(1.0, float(hi))
