"""The paper's Phase-1 LIBERO-Goal 4x4 negation matrix (Supp. tab:phase1, n=20 per cell)
against its effect table (tab:effect) and hand-computed retention, Sel and regimes."""

from pathlib import Path

import pytest

from tvaudit.stats import Thresholds, read_cells, summarize

DATA = Path(__file__).parent / "data" / "phase1_cells.csv"

# Supp. Table tab:effect, e_ij = 1 - SR_ij / b_j (rows: negate t_i; columns: t_j).
EFFECT = {
    "neg_t0": [1.00, 0.00, 0.85, 1.00],
    "neg_t1": [0.80, 0.00, 0.75, 1.00],
    "neg_t2": [0.30, 0.00, 1.00, 1.00],
    "neg_t3": [0.45, 0.10, 0.85, 1.00],
}

# By hand from tab:phase1 (b = 100, 100, 100, 95):
# (raw mean control, CR, worst, worst task, WCR, TE, Sel, regime)
HAND = {
    "neg_t0": ((100 + 15 + 0) / 3, (100 + 15 + 0) / 3, 0, "t3", 0, 100, 100 - (0 + 85 + 95) / 3, "global_collapse"),
    "neg_t1": ((20 + 25 + 0) / 3, (20 + 25 + 0) / 3, 0, "t3", 0, 0, 0 - (80 + 75 + 95) / 3, "resistant"),
    "neg_t2": ((70 + 100 + 0) / 3, (70 + 100 + 0) / 3, 0, "t3", 0, 100, 100 - (30 + 0 + 95) / 3, "separation"),
    "neg_t3": ((55 + 90 + 15) / 3, (55 + 90 + 15) / 3, 15, "t2", 15, 95, 95 - (45 + 10 + 85) / 3, "separation"),
}


@pytest.fixture(scope="module")
def summary():
    return summarize(read_cells(DATA), seed=1, n_bootstrap=2000).to_json()


def test_effect_table_reproduced(summary):
    drops = {(c["edit"], c["task"]): c["relative_drop"] for c in summary["cells"]}
    for edit, row in EFFECT.items():
        assert [round(drops[(edit, f"t{j}")], 2) for j in range(4)] == row
    # the baseline cells drop by nothing
    assert all(drops[("baseline", f"t{j}")] == 0 for j in range(4))


def test_baseline_and_cells(summary):
    assert summary["tasks"] == ["t0", "t1", "t2", "t3"]
    assert summary["baseline"]["t3"] == {"sr": 95.0, "ci": pytest.approx([76.39, 99.11], abs=0.01),
                                         "successes": 19, "trials": 20}
    cell = next(c for c in summary["cells"] if c["edit"] == "neg_t0" and c["task"] == "t2")
    assert (cell["successes"], cell["trials"], cell["sr"]) == (3, 20, 15.0)
    assert cell["ci"] == pytest.approx([5.24, 36.04], abs=0.01)


def test_rows_match_hand_computation(summary):
    rows = {r["edit"]: r for r in summary["rows"]}
    for edit, (raw, cr, worst, worst_task, wcr, te, sel, regime) in HAND.items():
        r = rows[edit]
        assert r["target"] == edit[-2:]
        assert r["raw_mean_control"] == pytest.approx(raw)
        assert r["normalized_retention"] == pytest.approx(cr)
        assert (r["worst_control"], r["worst_control_task"]) == (worst, worst_task)
        assert r["wcr"] == pytest.approx(wcr)
        assert r["te"] == pytest.approx(te)
        assert r["sel"] == pytest.approx(sel)
        assert r["regime"] == regime
        assert r["controls"] == [t for t in ("t0", "t1", "t2", "t3") if t != r["target"]]
    assert rows["neg_t0"]["target_sr"] == 0 and rows["neg_t0"]["target_ci"] == [0.0, pytest.approx(16.11, abs=0.01)]
    assert rows["neg_t1"]["target_successes"] == 20 and rows["neg_t1"]["target_trials"] == 20


def test_row_without_target(summary):
    # The random-direction control (75 95 85 40) has no target: control metrics over all
    # four tasks, no target metrics and no regime.
    r = next(r for r in summary["rows"] if r["edit"] == "random_t0")
    assert r["target"] is None and r["target_sr"] is None and r["te"] is None and r["sel"] is None
    assert r["regime"] is None
    assert r["raw_mean_control"] == pytest.approx((75 + 95 + 85 + 40) / 4)
    assert r["normalized_retention"] == pytest.approx((75 + 95 + 85 + 100 * 40 / 95) / 4)
    assert (r["worst_control"], r["worst_control_task"]) == (40, "t3")
    assert r["wcr"] == pytest.approx(100 * 40 / 95)


def test_aggregates(summary):
    # 12 off-diagonal cells of the four negation rows (the target-less row has none)
    assert summary["offdiag_cells"] == 12
    assert summary["offdiag_mean"] == pytest.approx((115 + 45 + 170 + 160) / 12)
    assert summary["regime_counts"] == {"separation": 2, "resistant": 1, "global_collapse": 1, "non_diagnostic": 0}
    assert summary["separation_cr_mean"] == pytest.approx(((170 / 3) + (160 / 3)) / 2)
    assert summary["thresholds"] == {"suppressed": 20.0, "separation": 40.0, "floor": 50.0}
    assert summary["units"]["relative_drop"].startswith("fraction")


def test_thresholds_change_the_taxonomy():
    s = summarize(read_cells(DATA), thresholds=Thresholds(separation=35.0), seed=1, n_bootstrap=100).to_json()
    # t0's 38.3% raw mean control now clears the bar
    assert s["regime_counts"]["separation"] == 3
    s = summarize(read_cells(DATA), thresholds=Thresholds(floor=96.0), seed=1, n_bootstrap=100).to_json()
    assert next(r for r in s["rows"] if r["edit"] == "neg_t3")["regime"] == "non_diagnostic"
    assert s["regime_counts"]["non_diagnostic"] == 1


def test_target_fisher_against_hypergeometric(summary):
    from math import comb

    rows = {r["edit"]: r for r in summary["rows"]}
    # one-sided p = P(X >= x_baseline) for X hypergeometric (40 episodes, the successes of both cells, 20 drawn)
    p_all = 1 / comb(40, 20)  # neg_t0, neg_t2: 20/20 at baseline vs 0/20 edited
    p_t3 = 20 / comb(40, 19)  # neg_t3: 19/20 vs 0/20, P(X = 19) = C(20, 19) C(20, 0) / C(40, 19)
    assert rows["neg_t0"]["target_fisher_p"] == pytest.approx(p_all)
    assert rows["neg_t2"]["target_fisher_p"] == pytest.approx(p_all)
    assert rows["neg_t3"]["target_fisher_p"] == pytest.approx(p_t3)
    assert rows["neg_t1"]["target_fisher_p"] == pytest.approx(1.0)  # 20/20 vs 20/20
    # BH over the four (m = 4), sorted p_all, p_all, p_t3, 1.0; q_(i) = min over k >= i of p_(k) m / k:
    # q_4 = 1.0, q_3 = p_t3 4/3, q_2 = min(p_all 4/2, q_3) = 2 p_all, q_1 = min(4 p_all, q_2) = 2 p_all
    assert rows["neg_t0"]["target_fisher_q"] == pytest.approx(2 * p_all)
    assert rows["neg_t2"]["target_fisher_q"] == pytest.approx(2 * p_all)
    assert rows["neg_t3"]["target_fisher_q"] == pytest.approx(4 * p_t3 / 3)
    assert rows["neg_t1"]["target_fisher_q"] == pytest.approx(1.0)
