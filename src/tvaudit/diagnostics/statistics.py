"""The statistics the diagnostics report, from scipy / scikit-learn / statsmodels.

Point estimates and p-values are the libraries' own calls. Resampling (10,000 bootstrap
resamples, 10,000 label permutations) goes through scipy.stats.bootstrap / permutation_test with
vectorized statistics built from scipy's pieces: Spearman's rho is Pearson's r of the mid-ranks
(scipy.stats.rankdata, scipy.stats.pearsonr), which is how scipy.stats.spearmanr defines it, and
ROC-AUC is the Mann-Whitney identity (R_1 - n_1 (n_1 + 1) / 2) / (n_1 n_0) on mid-ranks, which is
what sklearn's roc_auc_score equals with ties counted half; the tests check both against the
libraries' calls. A statistic that is undefined on a resample (one class only, a constant
sample) is NaN there; intervals leave those resamples out and say how many.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from functools import wraps

import numpy as np
from scipy import stats as sps
from sklearn.metrics import roc_auc_score

LEVEL = 0.95


def quiet(f: Callable) -> Callable:
    @wraps(f)
    def g(*args, **kw):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # constant samples: scipy warns and returns nan
            return f(*args, **kw)
    return g


@quiet
def spearman(x, y) -> float:
    return float(sps.spearmanr(x, y).statistic)


@quiet
def kendall(x, y) -> float:
    return float(sps.kendalltau(x, y).statistic)


def auc(scores, labels) -> float:
    """sklearn's ROC-AUC of `scores` for the binary `labels`; NaN with one class only."""
    labels = np.asarray(labels).astype(int)
    return float(roc_auc_score(labels, scores)) if 0 < labels.sum() < labels.size else float("nan")


@quiet
def spearman_rows(x, y, axis: int = -1) -> np.ndarray:
    """Spearman's rho along `axis` for every row at once (Pearson r of scipy's mid-ranks)."""
    return sps.pearsonr(sps.rankdata(x, axis=axis), sps.rankdata(y, axis=axis), axis=axis).statistic


@quiet
def auc_rows(scores, labels, axis: int = -1) -> np.ndarray:
    """ROC-AUC along `axis` for every row at once: the Mann-Whitney U of the positives over n_1 n_0."""
    scores, labels = np.moveaxis(np.asarray(scores, float), axis, -1), np.moveaxis(np.asarray(labels, float), axis, -1)
    n1 = labels.sum(axis=-1)
    n0 = labels.shape[-1] - n1
    r1 = (sps.rankdata(scores, axis=-1) * labels).sum(axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where((n1 > 0) & (n0 > 0), (r1 - n1 * (n1 + 1) / 2) / (n1 * n0), np.nan)


def bootstrap_ci(data: tuple, statistic: Callable, n_resamples: int, seed: int, paired: bool = True,
                 vectorized: bool = False) -> tuple[list[float] | None, int]:
    """Percentile CI (scipy.stats.bootstrap) over the resamples where the statistic is defined,
    and the number of resamples where it is not."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # NaN resamples make scipy's own interval NaN; ours leaves them out
        res = sps.bootstrap(data, statistic, n_resamples=n_resamples, paired=paired, vectorized=vectorized,
                            method="percentile", confidence_level=LEVEL, rng=np.random.default_rng(seed))
    dist = np.asarray(res.bootstrap_distribution, dtype=float).ravel()
    finite = dist[np.isfinite(dist)]
    if finite.size == 0:
        return None, int(dist.size)
    tail = 100 * (1 - LEVEL) / 2
    lo, hi = np.percentile(finite, [tail, 100 - tail])
    return [float(lo), float(hi)], int(dist.size - finite.size)


def label_permutation_spearman(x: np.ndarray, y: np.ndarray, mask: np.ndarray, seed: int,
                               n_permutations: int) -> tuple[float, float]:
    """Spearman of x[mask] vs y[mask] for two n x n matrices, and the two-sided p-value of permuting
    x's skill labels, rows and columns together (a Mantel test; scipy.stats.permutation_test, exact
    when n! <= n_permutations). The diagonal stays the diagonal under every permutation."""
    target = y[mask]

    def statistic(order: np.ndarray, axis: int = -1) -> np.ndarray:
        o = np.atleast_2d(order).astype(int)
        cells = x[o[:, :, None], o[:, None, :]][:, mask]
        rho = spearman_rows(cells, np.broadcast_to(target, cells.shape))
        return rho if order.ndim > 1 else rho[0]

    res = sps.permutation_test((np.arange(x.shape[0]),), statistic, permutation_type="pairings", vectorized=True,
                               n_resamples=n_permutations, alternative="two-sided", rng=np.random.default_rng(seed))
    return float(res.statistic), float(res.pvalue)
