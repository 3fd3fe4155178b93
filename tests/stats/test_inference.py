from itertools import product
from math import comb

import numpy as np
import pytest

from tvaudit.errors import TvauditError
from tvaudit.stats.inference import (
    benjamini_hochberg,
    bootstrap_mean_ci,
    cliffs_delta,
    cohens_dz,
    fisher_cells,
    paired_row_tests,
    spearman_permutation,
)

TARGET = [0.0, 10.0, 5.0, 30.0, 0.0, 20.0]
CONTROL = [60.0, 40.0, 55.0, 25.0, 70.0, 45.0]


def test_paired_tests_against_numpy_formulas():
    res = paired_row_tests(TARGET, CONTROL, seed=7, n_bootstrap=20_000)
    t, c = np.array(TARGET), np.array(CONTROL)
    d = c - t
    assert res["n"] == 6
    assert res["mean_gap"] == pytest.approx(d.mean())
    assert res["d_z"] == pytest.approx(d.mean() / np.sqrt(((d - d.mean()) ** 2).sum() / (d.size - 1)))
    pairs = [(ci > ti) - (ci < ti) for ci, ti in product(CONTROL, TARGET)]
    assert res["cliffs_delta"] == pytest.approx(sum(pairs) / len(pairs))
    # t statistic by hand, p from the t distribution
    from scipy.stats import t as tdist

    stat = d.mean() / (d.std(ddof=1) / np.sqrt(d.size))
    assert res["t_p"] == pytest.approx(2 * tdist.sf(abs(stat), d.size - 1))
    # exact one-sided signed-rank p by enumerating all 2^6 sign patterns
    ranks = np.argsort(np.argsort(np.abs(d))) + 1.0
    w_obs = ranks[d > 0].sum()
    ws = [sum(r for r, s in zip(ranks, signs, strict=True) if s) for signs in product([0, 1], repeat=d.size)]
    assert res["wilcoxon_p"] == pytest.approx(np.mean([w >= w_obs for w in ws]))
    lo, hi = res["bootstrap_ci"]
    assert lo < d.mean() < hi


def test_bootstrap_is_seeded_and_matches_resampling_by_hand():
    values = [43.9, 63.9, 46.1, 64.4, 48.3]
    a = bootstrap_mean_ci(values, seed=3, n_bootstrap=5000)
    assert a == bootstrap_mean_ci(values, seed=3, n_bootstrap=5000)
    rng = np.random.default_rng(3)
    v = np.array(values)
    means = np.array([v[rng.integers(0, 5, size=5)].mean() for _ in range(5000)])
    assert a == pytest.approx(tuple(np.percentile(means, [2.5, 97.5])))


def test_degenerate_samples_give_none_not_errors():
    res = paired_row_tests([0.0], [50.0], seed=0, n_bootstrap=10)
    assert res["d_z"] is None and res["t_p"] is None and res["mean_gap"] == 50
    res = paired_row_tests([10.0, 10.0], [10.0, 10.0], seed=0, n_bootstrap=10)
    assert res["wilcoxon_p"] is None and res["t_p"] is None and res["cliffs_delta"] == 0
    empty = paired_row_tests([], [], seed=0, n_bootstrap=10)
    assert empty["n"] == 0 and empty["mean_gap"] is None
    assert cohens_dz([5.0, 5.0]) is None
    with pytest.raises(TvauditError, match="equal-length"):
        paired_row_tests([1.0], [1.0, 2.0], seed=0)


def test_cliffs_delta_extremes():
    assert cliffs_delta([5, 6], [1, 2, 3]) == 1.0
    assert cliffs_delta([1], [5]) == -1.0


def test_fisher_against_hypergeometric():
    # 17/20 vs 0/20 (the relearning probe): one-sided p = P(X >= 17) under the hypergeometric
    n, k = 40, 17
    p = sum(comb(20, x) * comb(20, k - x) for x in range(17, 18)) / comb(n, k)
    assert fisher_cells(17, 20, 0, 20, "greater") == pytest.approx(p)
    assert fisher_cells(10, 20, 10, 20) == pytest.approx(1.0)


def test_spearman_permutation_exact_for_small_n():
    x = [1, 2, 3, 4, 5, 6]
    y = [2, 4, 5, 9, 10, 30]
    rho, p = spearman_permutation(x, y, seed=0, n_permutations=10_000)
    assert rho == pytest.approx(1.0)
    # 720 pairings < resamples: scipy enumerates them; only the identity and reverse are as extreme
    assert p == pytest.approx(2 / 720)
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=30), rng.normal(size=30)
    rho, p = spearman_permutation(a, b, seed=1, n_permutations=2000)
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    assert rho == pytest.approx(np.corrcoef(ra, rb)[0, 1])
    assert p == spearman_permutation(a, b, seed=1, n_permutations=2000)[1]
    with pytest.raises(TvauditError):
        spearman_permutation([1, 2], [1, 2], seed=0)


def test_benjamini_hochberg_by_hand():
    p = [0.01, 0.04, None, 0.03, 0.20]
    q = benjamini_hochberg(p)
    # sorted present p: 0.01, 0.03, 0.04, 0.20 (m=4); q_(i) = min over k >= i of p_(k) m / k
    expect = {0.01: 0.04, 0.03: min(0.06, 4 * 0.04 / 3), 0.04: 4 * 0.04 / 3, 0.20: 0.20}
    assert q[2] is None
    for pi, qi in zip(p, q, strict=True):
        if pi is not None:
            assert qi == pytest.approx(expect[pi])
    assert benjamini_hochberg([None]) == [None]
