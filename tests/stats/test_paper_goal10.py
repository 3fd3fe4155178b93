"""The paper's complete 10x10 LIBERO-Goal matrix. The paper prints only per-row statistics
(Supp. tab:seli, tab:threshsens, main text), so data/goal10_cells.csv is a 20-trial counts
table reconstructed to reproduce every one of them; this test checks that summarize
recovers the published values from the cells."""

import csv
from pathlib import Path

import numpy as np
import pytest
from scipy import stats as sps

from tvaudit.stats import read_cells, summarize

DATA = Path(__file__).parent / "data" / "goal10_cells.csv"

# tab:seli: skill -> (b_i, TE_i, Sel_i, CR_i, WCR_i)
SELI = {
    "t0": (95, 95, 40.0, 44, 0), "t2": (100, 100, 65.6, 64, 0), "t3": (95, 90, 42.2, 51, 0),
    "t5": (100, 100, 66.1, 65, 5), "t6": (100, 85, 50.0, 64, 5),
    "t1": (100, 0, -54.4, 44, 5), "t4": (100, 70, -18.9, 10, 0), "t7": (100, 0, -61.1, 37, 0),
    "t8": (100, 100, 1.7, 0, 0), "t9": (95, 95, -3.9, 0, 0),
}
REGIME = {**dict.fromkeys(["t0", "t2", "t3", "t5", "t6"], "separation"),
          **dict.fromkeys(["t1", "t4", "t7"], "resistant"), **dict.fromkeys(["t8", "t9"], "global_collapse")}
# tab:threshsens footnote: separation-row raw mean control SR
RAW_MEAN = {"t0": 43.9, "t3": 51.1, "t6": 63.3, "t2": 63.9, "t5": 64.4}
# tab:crosswalk: selection-panel normalized CR per separation row
CROSSWALK_CR = {"t0": 43.9, "t2": 64.3, "t3": 51.5, "t5": 65.4, "t6": 63.9}


def by_hand() -> dict[str, tuple[float, float]]:
    """target -> (target SR, raw mean control SR), percent, read from the CSV without tvaudit."""
    with open(DATA, newline="") as f:
        sr = {(r["edit"], r["task"]): 100 * int(r["successes"]) / int(r["trials"]) for r in csv.DictReader(f)}
    tasks = [f"t{i}" for i in range(10)]
    return {t: (sr[f"neg_{t}", t], np.mean([sr[f"neg_{t}", j] for j in tasks if j != t])) for t in tasks}


@pytest.fixture(scope="module")
def summary():
    # the paper's seed and resample count (Supp. B; its own recompute script is not part of tvaudit)
    return summarize(read_cells(DATA), seed=20260725, n_bootstrap=100_000).to_json()


def test_selectivity_table(summary):
    rows = {r["target"]: r for r in summary["rows"]}
    for skill, (b, te, sel, cr, wcr) in SELI.items():
        r = rows[skill]
        assert r["target_baseline_sr"] == b
        assert r["te"] == pytest.approx(te)
        assert round(r["sel"], 1) == sel
        assert round(r["normalized_retention"]) == cr
        assert round(r["wcr"]) == wcr
        assert r["regime"] == REGIME[skill]
    for skill, raw in RAW_MEAN.items():
        assert round(rows[skill]["raw_mean_control"], 1) == raw
    for skill, cr in CROSSWALK_CR.items():
        assert round(rows[skill]["normalized_retention"], 1) == cr


def test_regimes_and_aggregates(summary):
    assert summary["regime_counts"] == {"separation": 5, "resistant": 3, "global_collapse": 2, "non_diagnostic": 0}
    assert round(summary["offdiag_mean"], 1) == 37.7  # \GoalAllOffdiag
    assert summary["offdiag_cells"] == 90
    assert round(summary["separation_cr_mean"], 1) == 57.8  # \GoalSepCRnorm


def test_threshold_sensitivity_table(summary):
    by_sep = {e["separation"]: e["counts"] for e in summary["threshold_sensitivity"] if e["varied"] == "separation"}
    expect = {30: (5, 3, 2), 35: (5, 3, 2), 40: (5, 3, 2), 45: (4, 3, 3), 50: (4, 3, 3)}
    for threshold, (sep, res, gc) in expect.items():
        c = by_sep[threshold]
        assert (c["separation"], c["resistant"], c["global_collapse"]) == (sep, res, gc)
    by_sup = {e["suppressed"]: e["counts"] for e in summary["threshold_sensitivity"] if e["varied"] == "suppressed"}
    # t4's 30% target counts as suppressed (with collapsed controls) once the cutoff reaches 30
    assert by_sup[30.0]["global_collapse"] == 3 and by_sup[30.0]["resistant"] == 2
    # t6's 15% target falls out of suppression below 15
    assert by_sup[10.0]["separation"] == 4 and by_sup[10.0]["resistant"] == 4
    assert all(e["separation"] == 40.0 for e in summary["threshold_sensitivity"] if e["varied"] == "suppressed")


def test_paired_tests_on_separation_rows(summary):
    t = summary["paired_tests"]["separation"]
    # main text: targets 4.0%, controls 57.3%, gap 53.3 pp, CI [45.7, 61.0], d_z 5.3, Cliff 1.0;
    # Supp. B: one-sided Wilcoxon 0.031 (the n=5 floor 1/32)
    assert t["n"] == 5
    assert round(t["mean_target"], 1) == 4.0 and round(t["mean_control"], 1) == 57.3
    assert round(t["mean_gap"], 1) == 53.3
    assert [round(x, 1) for x in t["bootstrap_ci"]] == [45.7, 61.0]
    assert round(t["d_z"], 1) == 5.3
    assert t["cliffs_delta"] == 1.0
    assert t["wilcoxon_p"] == pytest.approx(1 / 32)
    # The paper prints 2.9e-4 for the paired t; these cells give 2.85e-4. Check the
    # value against the t distribution directly, on gaps read from the CSV by hand.
    hand = by_hand()
    gap = np.array([hand[s][1] - hand[s][0] for s, regime in REGIME.items() if regime == "separation"])
    t_stat = gap.mean() / (gap.std(ddof=1) / np.sqrt(gap.size))
    assert t["mean_gap"] == pytest.approx(gap.mean())
    assert t["t_p"] == pytest.approx(2 * sps.t.sf(t_stat, gap.size - 1))
    assert t["t_p"] == pytest.approx(2.9e-4, abs=0.1e-4)


def test_classified_rows_tests(summary):
    t = summary["paired_tests"]["classified"]
    assert t["n"] == 10
    hand = by_hand()
    # tab:seli's b_i - TE_i: 0 0 5 0 15 (separation), 100 30 100 (resistant), 0 0 (collapse) -> 25.0
    assert t["mean_target"] == pytest.approx(25.0) == np.mean([target for target, _ in hand.values()])
    assert t["mean_control"] == pytest.approx(np.mean([control for _, control in hand.values()]))


def test_heldout_table():
    """Supp. tab:heldout: each separation row at its alpha* on held-out states 20-39
    (data/heldout_goal10_cells.csv reconstructed to match the printed per-row values)."""
    s = summarize(read_cells(DATA.with_name("heldout_goal10_cells.csv")), seed=0, n_bootstrap=1000).to_json()
    # target -> (raw mean control, normalized retention, worst control), percent
    expect = {"t0": (74, 78, 35), "t2": (62, 65, 0), "t3": (47, 48, 0), "t5": (62, 65, 0), "t6": (4, 4, 0)}
    rows = {r["target"]: r for r in s["rows"]}
    assert set(rows) == set(expect)
    for skill, (raw, cr, worst) in expect.items():
        r = rows[skill]
        assert (r["target_successes"], r["target_trials"]) == (0, 20)
        assert round(r["raw_mean_control"]) == raw
        assert round(r["normalized_retention"]) == cr
        assert r["worst_control"] == worst
    assert all(85 <= b["sr"] <= 100 for b in s["baseline"].values())
    # \HeldoutCRnorm = 52%: the mean over the five rows
    assert round(sum(r["normalized_retention"] for r in rows.values()) / 5) == 52
    # at its alpha* = 1.25, t6's controls collapse (3.9% raw): the taxonomy calls it a global collapse
    assert rows["t6"]["regime"] == "global_collapse"
    assert s["regime_counts"] == {"separation": 4, "resistant": 0, "global_collapse": 1, "non_diagnostic": 0}
