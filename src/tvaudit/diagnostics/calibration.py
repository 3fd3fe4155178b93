"""Calibration of the alignment score against the audit's own outcomes (paper Supp. E, G):

- ROC-AUC of AS_i against "suppressed" (target SR <= the suppressed threshold at the matrix
  alpha), p from the Mann-Whitney U test;
- Spearman of AS_i against the target (diagonal) SR;
- Spearman and Kendall of AS_i against alpha_sup_i, the smallest swept alpha whose target SR is
  at or below the suppressed threshold (skills the sweep never suppresses are left out and listed);
- Spearman of the per-cell shift E||dh|| of skill j under tau_i's probe step against the
  off-diagonal drop b_j - SR_ij (points); the cells share rows and columns, so its p permutes
  skill labels (statistics.label_permutation_spearman) and its CI resamples rows.

Skills are those with a diagnostic baseline (>= the floor). Every statistic comes with a seeded
percentile bootstrap CI (scipy.stats.bootstrap; resamples where the statistic is undefined, e.g.
one class only, are left out and counted) and the family's p-values are BH-adjusted (statsmodels).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, ClassVar, Literal

import numpy as np
from scipy import stats as sps

from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import Seed, Trials
from tvaudit.diagnostics.base import Diagnostic, Tick
from tvaudit.diagnostics.statistics import (
    LEVEL,
    auc,
    auc_rows,
    bootstrap_ci,
    kendall,
    label_permutation_spearman,
    spearman,
    spearman_rows,
)
from tvaudit.stats.inference import benjamini_hochberg


def _test(name: str, x_name: str, y_name: str, units: str, n: int) -> dict[str, Any]:
    return {"name": name, "x": x_name, "y": y_name, "units": units, "n": n, "statistic": None, "ci": None,
            "p": None, "p_method": None, "q": None, "bootstrap_undefined": None}


def _skill_test(name: str, stat_name: str, x: np.ndarray, y: np.ndarray, statistic, resampled, p_value,
                n_bootstrap: int, seed: int, y_name: str) -> dict[str, Any]:
    """statistic: the library's call; resampled: (a vectorized equal of it or None, so the bootstrap loops)."""
    t = _test(name, "alignment score (eps mean)", y_name, "skills", int(x.size))
    t["statistic_name"] = stat_name
    value = statistic(x, y)
    if x.size < 3 or not np.isfinite(value):
        t["reason"] = "fewer than 3 skills, or the statistic is undefined (one class, or a constant sample)"
        return t
    t["statistic"] = value
    t["p"], t["p_method"] = p_value(x, y)
    t["ci"], t["bootstrap_undefined"] = bootstrap_ci((x, y), resampled or statistic, n_bootstrap, seed,
                                                     vectorized=resampled is not None)
    return t


def calibrate(scores: Mapping[str, float | None], target_sr: Mapping[str, float], suppressed: Mapping[str, bool],
              alpha_sup: Mapping[str, float | None], cells: Sequence[tuple[str, str, float, float]],
              n_bootstrap: int = 10_000, seed: int = 0, n_permutations: int = 10_000) -> dict[str, Any]:
    """The calibration tests over the skills of `target_sr` (the diagnostic ones) and the
    off-diagonal `cells` (row i, skill j, shift, drop), with BH-adjusted q over the family."""
    skills = [s for s in target_sr if scores.get(s) is not None]
    a = np.array([scores[s] for s in skills], dtype=float)
    sup = np.array([suppressed[s] for s in skills], dtype=float)
    sr = np.array([target_sr[s] for s in skills], dtype=float)
    tests = [
        _skill_test("auc_suppressed", "ROC-AUC", a, sup, auc, auc_rows,
                    lambda x, y: (float(sps.mannwhitneyu(x[y == 1], x[y == 0], alternative="two-sided").pvalue),
                                  "Mann-Whitney U, two-sided"), n_bootstrap, seed, "suppressed at the matrix alpha"),
        _skill_test("spearman_target_sr", "Spearman rho", a, sr, spearman, spearman_rows,
                    lambda x, y: (float(sps.spearmanr(x, y).pvalue), "scipy spearmanr, two-sided"), n_bootstrap, seed,
                    "target SR at the matrix alpha"),
    ]
    with_sup = [s for s in skills if alpha_sup.get(s) is not None]
    x = np.array([scores[s] for s in with_sup], dtype=float)
    y = np.array([alpha_sup[s] for s in with_sup], dtype=float)
    for name, stat_name, f, fv, p in (
            ("spearman_alpha_sup", "Spearman rho", spearman, spearman_rows,
             lambda x, y: (float(sps.spearmanr(x, y).pvalue), "scipy spearmanr, two-sided")),
            ("kendall_alpha_sup", "Kendall tau-b", kendall, None,
             lambda x, y: (float(sps.kendalltau(x, y).pvalue), "scipy kendalltau, two-sided"))):
        t = _skill_test(name, stat_name, x, y, f, fv, p, n_bootstrap, seed, "alpha_sup (smallest suppressing alpha)")
        t["excluded"] = [s for s in skills if s not in with_sup]
        tests.append(t)
    tests.append(_cell_test(cells, n_bootstrap, seed, n_permutations))
    for t, q in zip(tests, benjamini_hochberg([t["p"] for t in tests]), strict=True):
        t["q"] = q
    per_skill = {s: {"alignment_score": scores[s], "target_sr": target_sr[s], "suppressed": bool(suppressed[s]),
                     "alpha_sup": alpha_sup.get(s)} for s in skills}
    return {"skills": skills, "per_skill": per_skill, "n_bootstrap": n_bootstrap, "ci_level": LEVEL, "seed": seed,
            "n_permutations": n_permutations, "multiple_testing": "Benjamini-Hochberg over the tests with a p-value",
            "tests": tests}


def _cell_test(cells: Sequence[tuple[str, str, float, float]], n_bootstrap: int, seed: int,
               n_permutations: int) -> dict[str, Any]:
    t = _test("spearman_shift_drop", "per-cell hidden-state shift (eps mean)", "off-diagonal drop b_j - SR_ij (pp)",
              "off-diagonal cells", len(cells))
    t["statistic_name"] = "Spearman rho"
    rows = sorted({c[0] for c in cells})
    names = sorted({c[0] for c in cells} | {c[1] for c in cells})
    shift, drop = np.array([c[2] for c in cells]), np.array([c[3] for c in cells])
    if len(cells) < 3 or np.ptp(shift) == 0 or np.ptp(drop) == 0:
        t["reason"] = "fewer than 3 cells, or a constant sample"
        return t
    t["statistic"] = spearman(shift, drop)
    n = len(names)
    x, y = np.full((n, n), np.nan), np.full((n, n), np.nan)
    for i, j, s, d in cells:
        x[names.index(i), names.index(j)] = s
        y[names.index(i), names.index(j)] = d
    mask = ~np.isnan(y)
    x[np.isnan(x)] = 0.0  # never read: permutations keep the diagonal on the diagonal; absent cells are masked
    _, t["p"] = label_permutation_spearman(x, y, mask, seed, n_permutations)
    t["p_method"] = "skill-label permutation of the shift matrix (rows and columns together)"
    by_row = {r: [k for k, c in enumerate(cells) if c[0] == r] for r in rows}

    def row_statistic(sample: np.ndarray) -> float:
        idx = [k for r in sample for k in by_row[rows[int(r)]]]
        return spearman(shift[idx], drop[idx])

    t["ci"], t["bootstrap_undefined"] = bootstrap_ci((np.arange(len(rows)),), row_statistic, n_bootstrap, seed,
                                                     paired=False)
    t["bootstrap_units"] = "rows (negated targets), their cells together"
    return t


@register
class CalibrationEntry(Diagnostic):
    """AS against the audit's outcomes: AUC, Spearman, Kendall, with bootstrap CIs and BH."""

    kind: Literal["calibration"] = "calibration"
    n_bootstrap: Trials = 10_000
    n_permutations: Trials = 10_000
    seed: Seed = 0
    section: ClassVar[str] = "calibration"
    reads: ClassVar[frozenset[str]] = frozenset({"matrix", "outcomes"})
    after: ClassVar[tuple[str, ...]] = ("alignment",)
    requires: ClassVar[tuple[str, ...]] = ("alignment",)

    def depends(self, run) -> Any:
        return {"matrix": run.matrix_outcomes(), "alpha_sup": run.alpha_sup(), "alignment": run.results["alignment"]}

    def compute(self, run, tick: Tick) -> dict[str, Any]:
        m, alignment = run.matrix_outcomes(), run.results["alignment"]
        diagnostic = [s for s in m["targets"] if m["diagnostic"].get(s) and s in m["matrix"][s]]
        shift = alignment["shift"]
        cells = [(i, j, float(np.mean(shift[i][j])), m["baseline"][j] - m["matrix"][i][j])
                 for i in diagnostic for j in m["skills"] if j != i and i in shift and j in shift[i]]
        out = calibrate(alignment["mean"], {s: m["matrix"][s][s] for s in diagnostic},
                        {s: m["suppressed"][s] for s in diagnostic}, run.alpha_sup(), cells, self.n_bootstrap,
                        self.seed, self.n_permutations)
        tick()
        return {**out, "matrix_alpha": m["alpha"], "suppressed_threshold": m["suppressed_threshold"],
                "floor": m["floor"], "non_diagnostic": [s for s in m["targets"] if s not in diagnostic],
                "alpha_sup": run.alpha_sup(), "sweep_alphas": run.sweep_alphas()}
