"""Inferential statistics over rows and cells (scipy / statsmodels where they provide it).

Rows are paired: a row's target SR and its mean control SR come from the same
edited policy on the same fixed initial states.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy import stats as sps
from statsmodels.stats.multitest import multipletests

from tvaudit.errors import TvauditError


def _finite(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def bootstrap_mean_ci(
    values: Sequence[float], *, seed: int, n_bootstrap: int = 100_000, level: float = 0.95
) -> tuple[float, float]:
    """Percentile CI of the mean from resampling the values (rows) with replacement."""
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        raise TvauditError("bootstrap needs at least one value")
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, v.size, size=(n_bootstrap, v.size))].mean(axis=1)
    tail = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(means, [tail, 100.0 - tail])
    return float(lo), float(hi)


def cohens_dz(differences: Sequence[float]) -> float | None:
    """Paired effect size: mean difference / SD of differences (ddof=1); None if undefined."""
    d = np.asarray(differences, dtype=float)
    if d.size < 2:
        return None
    sd = d.std(ddof=1)
    return float(d.mean() / sd) if sd > 0 else None


def cliffs_delta(a: Sequence[float], b: Sequence[float]) -> float:
    """P(a > b) - P(a < b) over all pairs (1.0: every a above every b)."""
    x = np.asarray(a, dtype=float)[:, None]
    y = np.asarray(b, dtype=float)[None, :]
    if x.size == 0 or y.size == 0:
        raise TvauditError("Cliff's delta needs two non-empty samples")
    return float(((x > y).sum() - (x < y).sum()) / (x.size * y.size))


def paired_row_tests(
    target_sr: Sequence[float], control_sr: Sequence[float], *, seed: int, n_bootstrap: int = 100_000
) -> dict[str, object]:
    """Target SR vs same-row mean control SR over n rows (gap = control - target, points).

    Returns n, means, mean gap with a row-bootstrap 95% CI, d_z, Cliff's delta,
    the two-sided paired t p-value and the one-sided Wilcoxon signed-rank p-value
    (controls above targets). Fields that a sample this small cannot give are None.
    """
    t = np.asarray(target_sr, dtype=float)
    c = np.asarray(control_sr, dtype=float)
    if t.shape != c.shape:
        raise TvauditError(f"paired tests need equal-length samples, got {t.size} and {c.size}")
    out: dict[str, object] = {
        "n": int(t.size), "mean_target": None, "mean_control": None, "mean_gap": None,
        "bootstrap_ci": None, "d_z": None, "cliffs_delta": None, "t_p": None, "wilcoxon_p": None,
        "seed": seed, "n_bootstrap": n_bootstrap,
    }
    if t.size == 0:
        return out
    gap = c - t
    out.update(
        mean_target=float(t.mean()), mean_control=float(c.mean()), mean_gap=float(gap.mean()),
        bootstrap_ci=list(bootstrap_mean_ci(gap, seed=seed, n_bootstrap=n_bootstrap)),
        d_z=cohens_dz(gap), cliffs_delta=cliffs_delta(c, t),
    )
    if t.size >= 2 and gap.std() > 0:
        out["t_p"] = _finite(sps.ttest_rel(c, t).pvalue)
    if np.any(gap != 0):
        out["wilcoxon_p"] = _finite(sps.wilcoxon(c, t, alternative="greater").pvalue)
    return out


def fisher_cells(
    successes_a: int, trials_a: int, successes_b: int, trials_b: int, alternative: str = "two-sided"
) -> float:
    """Fisher exact p for two cells x_a/n_a vs x_b/n_b ("greater": a's rate above b's)."""
    table = [[successes_a, trials_a - successes_a], [successes_b, trials_b - successes_b]]
    return float(sps.fisher_exact(table, alternative=alternative).pvalue)


def spearman_permutation(
    x: Sequence[float], y: Sequence[float], *, seed: int, n_permutations: int = 10_000,
    alternative: str = "two-sided",
) -> tuple[float, float]:
    """Spearman rho with a permutation p-value (pairings shuffled, seeded)."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.size != y.size or x.size < 3:
        raise TvauditError(f"Spearman needs two equal-length samples of >= 3 values, got {x.size} and {y.size}")
    if np.ptp(x) == 0 or np.ptp(y) == 0:
        raise TvauditError("Spearman is undefined for a constant sample")

    # Shuffle y's ranks against x's fixed ranks: a one-sample "pairings" test, which scipy
    # enumerates exactly when n! <= n_permutations; rho is then the Pearson r of the ranks.
    rx = sps.rankdata(x)
    rx = (rx - rx.mean()) / np.linalg.norm(rx - rx.mean())

    def rho(ry: np.ndarray, axis: int = -1) -> np.ndarray:
        ry = ry - ry.mean(axis=axis, keepdims=True)
        return (ry * rx).sum(axis=axis) / np.linalg.norm(ry, axis=axis)

    res = sps.permutation_test(
        (sps.rankdata(y),), rho, permutation_type="pairings", n_resamples=n_permutations,
        alternative=alternative, vectorized=True, rng=np.random.default_rng(seed),
    )
    return float(res.statistic), float(res.pvalue)


def benjamini_hochberg(p_values: Sequence[float | None], alpha: float = 0.05) -> list[float | None]:
    """BH-adjusted q-values (statsmodels fdr_bh); None entries stay None and are not counted."""
    present = [i for i, p in enumerate(p_values) if p is not None]
    q: list[float | None] = [None] * len(p_values)
    if present:
        adjusted = multipletests([p_values[i] for i in present], alpha=alpha, method="fdr_bh")[1]
        for i, value in zip(present, adjusted, strict=True):
            q[i] = float(value)
    return q
