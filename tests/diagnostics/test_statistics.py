"""The diagnostics' statistics against scipy / scikit-learn / statsmodels called directly."""

import itertools
import warnings

import numpy as np
import pytest
from scipy import stats as sps
from sklearn.metrics import roc_auc_score
from statsmodels.stats.multitest import multipletests

from tvaudit.diagnostics.calibration import calibrate
from tvaudit.diagnostics.interference import cosine_survival, interference_graph
from tvaudit.diagnostics.statistics import (
    auc_rows,
    label_permutation_spearman,
    spearman_rows,
)


def test_vectorized_spearman_and_auc_equal_the_library_calls_with_ties():
    rng = np.random.default_rng(0)
    x = rng.integers(0, 4, size=(300, 9)).astype(float)  # many ties
    y = rng.integers(0, 5, size=(300, 9)).astype(float)
    labels = rng.integers(0, 2, size=(300, 9))
    rho = spearman_rows(x, y)
    auc = auc_rows(x, labels)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for r in range(300):
            expected = sps.spearmanr(x[r], y[r]).statistic
            assert (np.isnan(rho[r]) and np.isnan(expected)) or rho[r] == pytest.approx(expected, abs=1e-12)
            if 0 < labels[r].sum() < 9:
                assert auc[r] == pytest.approx(roc_auc_score(labels[r], x[r]), abs=1e-12)
            else:
                assert np.isnan(auc[r])


def test_label_permutation_p_is_exact_for_small_n():
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=(4, 4)), rng.normal(size=(4, 4))
    mask = ~np.eye(4, dtype=bool)
    rho, p = label_permutation_spearman(x, y, mask, seed=0, n_permutations=1000)
    observed = sps.spearmanr(x[mask], y[mask]).statistic
    null = [sps.spearmanr(x[np.ix_(o, o)][mask], y[mask]).statistic for o in map(list, itertools.permutations(range(4)))]
    assert rho == pytest.approx(observed)
    # scipy's two-sided exact p: twice the smaller tail, tails counted with ties (<= / >=)
    exact = min(1.0, 2 * min(np.mean(np.array(null) >= observed - 1e-12), np.mean(np.array(null) <= observed + 1e-12)))
    assert p == pytest.approx(exact)


def _direct_ci(data, f, n, seed):
    res = sps.bootstrap(data, f, paired=True, vectorized=False, n_resamples=n, method="percentile",
                        rng=np.random.default_rng(seed))
    d = np.asarray(res.bootstrap_distribution)
    d = d[np.isfinite(d)]
    return list(np.percentile(d, [2.5, 97.5]))


def test_calibration_matches_scipy_sklearn_and_statsmodels_called_directly():
    skills = [f"t{k}" for k in range(8)]
    scores = dict(zip(skills, [1.21, 0.82, 1.05, 0.97, 1.10, 1.03, 0.86, 1.01], strict=True))
    target_sr = dict(zip(skills, [0.0, 100.0, 0.0, 5.0, 0.0, 15.0, 30.0, 100.0], strict=True))
    suppressed = {s: target_sr[s] <= 20 for s in skills}
    alpha_sup = dict(zip(skills, [0.5, None, 0.75, 1.0, 0.5, 1.25, 1.5, None], strict=True))
    rng = np.random.default_rng(2)
    cells = [(i, j, float(rng.normal()), float(rng.integers(0, 100))) for i in skills for j in skills if i != j]
    n = 400
    out = calibrate(scores, target_sr, suppressed, alpha_sup, cells, n_bootstrap=n, seed=5, n_permutations=200)
    t = {x["name"]: x for x in out["tests"]}
    a = np.array([scores[s] for s in skills])
    y = np.array([suppressed[s] for s in skills], dtype=int)
    sr = np.array([target_sr[s] for s in skills])
    assert t["auc_suppressed"]["statistic"] == pytest.approx(roc_auc_score(y, a))
    assert t["auc_suppressed"]["p"] == pytest.approx(sps.mannwhitneyu(a[y == 1], a[y == 0]).pvalue)

    def auc(s, lab):
        return roc_auc_score(lab, s) if 0 < lab.sum() < lab.size else np.nan

    assert t["auc_suppressed"]["ci"] == pytest.approx(_direct_ci((a, y), auc, n, 5))
    rho = sps.spearmanr(a, sr)
    assert (t["spearman_target_sr"]["statistic"], t["spearman_target_sr"]["p"]) == pytest.approx((rho.statistic, rho.pvalue))
    assert t["spearman_target_sr"]["ci"] == pytest.approx(_direct_ci((a, sr), lambda u, v: sps.spearmanr(u, v).statistic, n, 5))
    have = [s for s in skills if alpha_sup[s] is not None]
    xs, ys = np.array([scores[s] for s in have]), np.array([alpha_sup[s] for s in have])
    kt = sps.kendalltau(xs, ys)
    assert t["kendall_alpha_sup"]["n"] == 6 and t["kendall_alpha_sup"]["excluded"] == ["t1", "t7"]
    assert (t["kendall_alpha_sup"]["statistic"], t["kendall_alpha_sup"]["p"]) == pytest.approx((kt.statistic, kt.pvalue))
    assert t["spearman_alpha_sup"]["statistic"] == pytest.approx(sps.spearmanr(xs, ys).statistic)
    shift, drop = [c[2] for c in cells], [c[3] for c in cells]
    assert t["spearman_shift_drop"]["statistic"] == pytest.approx(sps.spearmanr(shift, drop).statistic)
    ps = [x["p"] for x in out["tests"]]
    assert [x["q"] for x in out["tests"]] == pytest.approx(list(multipletests(ps, method="fdr_bh")[1]))


def test_a_calibration_with_one_class_says_so_instead_of_a_number():
    scores = {"a": 1.0, "b": 0.9, "c": 1.1}
    out = calibrate(scores, {"a": 0.0, "b": 0.0, "c": 10.0}, {"a": True, "b": True, "c": True}, {}, [],
                    n_bootstrap=50)
    t = {x["name"]: x for x in out["tests"]}
    assert t["auc_suppressed"]["statistic"] is None and "one class" in t["auc_suppressed"]["reason"]
    assert t["auc_suppressed"]["q"] is None and t["spearman_alpha_sup"]["n"] == 0


def test_interference_graph_by_hand():
    skills = ["a", "b", "c", "d"]
    base = {"a": 100.0, "b": 90.0, "c": 80.0, "d": 100.0}
    matrix = {"a": {"a": 0.0, "b": 30.0, "c": 70.0, "d": 40.0},   # drops b by 60, c by 10, d by 60
              "b": {"a": 20.0, "b": 10.0, "c": 30.0, "d": 100.0},  # a by 80, c by 50
              "c": {"a": 0.0, "b": 0.0, "c": 60.0, "d": 0.0},      # resistant: no edges by the paper's rule
              "d": {"a": 100.0, "b": 90.0, "c": 80.0, "d": 0.0}}
    suppressed = {"a": True, "b": True, "c": False, "d": True}
    g = interference_graph(skills, base, matrix, suppressed, drop=50)
    assert {(e["source"], e["target"]) for e in g["edges"]} == {("a", "b"), ("a", "d"), ("b", "a"), ("b", "c")}
    assert g["out_degree"] == {"a": 2, "b": 2, "c": 0, "d": 0} and g["hubs"] == ["a", "b"]
    assert g["clusters"] == [["a", "b", "c", "d"]]
    every = interference_graph(skills, base, matrix, suppressed, drop=50, sources="all")
    assert {e["target"] for e in every["edges"] if e["source"] == "c"} == {"a", "b", "d"}
    assert interference_graph(skills, base, matrix, suppressed, drop=85)["clusters"] == []


def test_cosine_survival_is_spearman_over_off_diagonal_cells():
    skills = ["a", "b", "c", "d"]
    rng = np.random.default_rng(4)
    cos = rng.uniform(-0.2, 0.2, size=(4, 4))
    cos = (cos + cos.T) / 2
    np.fill_diagonal(cos, 1.0)
    base = {s: 100.0 for s in skills}
    base["d"] = 0.0  # a control with no baseline has no survival ratio
    matrix = {i: {j: float(rng.integers(0, 100)) for j in skills} for i in skills}
    out = cosine_survival(skills, {"all": cos.tolist()}, base, matrix, seed=0, n_permutations=100)["by_component"]["all"]
    xs = [cos[a, b] for a, i in enumerate(skills) for b, j in enumerate(skills) if a != b and j != "d"]
    ys = [matrix[i][j] / 100.0 for i in skills for j in skills if i != j and j != "d"]
    assert out["n_cells"] == 9 and out["rho"] == pytest.approx(sps.spearmanr(xs, ys).statistic)
    assert 0 < out["p_permutation"] <= 1
