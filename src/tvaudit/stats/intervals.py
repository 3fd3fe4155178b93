"""Success rates and Wilson 95% intervals, in percent."""

from __future__ import annotations

from typing import Any

from statsmodels.stats.proportion import proportion_confint


def success_rate(successes: int, trials: int) -> float:
    """SR in percent (0-100)."""
    return 100.0 * successes / trials


def wilson_interval(successes: int, trials: int, level: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for successes/trials, in percent (0/20 -> [0, 16.1])."""
    lo, hi = proportion_confint(successes, trials, alpha=1.0 - level, method="wilson")
    # statsmodels returns tiny negative / >1 values from float error at the edges.
    return 100.0 * max(0.0, float(lo)), 100.0 * min(1.0, float(hi))


def cell_counts(successes: int, trials: int) -> dict[str, Any]:
    """One cell as summary.json writes it: x/n, its SR and Wilson interval (percent); SR and interval None
    without a trial (every episode errored)."""
    return {"successes": successes, "trials": trials, "sr": success_rate(successes, trials) if trials else None,
            "ci": list(wilson_interval(successes, trials)) if trials else None}
