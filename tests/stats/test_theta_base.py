"""theta_base's cells in a counts table: b_base(target) beside each row and the flag that the base already
performs the target; the rows, their regimes and the aggregates are those of the table without them."""

import pytest

from tvaudit.errors import TvauditError
from tvaudit.report.tables import matrix_table, unit_table
from tvaudit.stats import Cell, summarize, validate_cells

BASELINE = {"a": (20, 20), "b": (18, 20), "c": (16, 20)}
ROWS = [("neg_a", "a", {"a": (0, 20), "b": (17, 20), "c": (15, 20)}),  # separation
        ("neg_b", "b", {"a": (19, 20), "b": (12, 20), "c": (16, 20)}),  # resistant
        ("neg_c", "c", {"a": (2, 20), "b": (1, 20), "c": (0, 20)})]  # global collapse
THETA_BASE = {"a": (0, 20), "b": (10, 20), "c": (3, 20)}  # b: exactly 50 %, so the flag is inclusive


def table(with_base: bool):
    cells = [Cell("baseline", None, t, x, n) for t, (x, n) in BASELINE.items()]
    if with_base:
        cells += [Cell("theta_base", None, t, x, n) for t, (x, n) in THETA_BASE.items()]
    for edit, target, counts in ROWS:
        cells += [Cell(edit, target, t, x, n) for t, (x, n) in counts.items()]
    return cells


def test_each_row_gets_b_base_and_the_flag_by_hand():
    s = summarize(table(True), n_bootstrap=100)
    rows = {r.edit: r for r in s.rows}
    assert list(rows) == ["neg_a", "neg_b", "neg_c"]  # theta_base is not a row
    assert (rows["neg_a"].base_sr, rows["neg_a"].base_performs) == (0.0, False)
    assert (rows["neg_b"].base_sr, rows["neg_b"].base_performs) == (50.0, True)
    assert (rows["neg_c"].base_sr, rows["neg_c"].base_performs) == (15.0, False)
    assert {t: (c.successes, c.trials) for t, c in s.theta_base.items()} == THETA_BASE


def test_the_matrix_statistics_do_not_read_theta_base():
    with_base, without = summarize(table(True), n_bootstrap=100), summarize(table(False), n_bootstrap=100)
    assert without.theta_base is None and all(r.base_sr is None and r.base_performs is None for r in without.rows)
    assert [r.regime for r in with_base.rows] == ["separation", "resistant", "global_collapse"]
    keep = ("regime", "raw_mean_control", "normalized_retention", "te", "sel", "target_fisher_q")
    for a, b in zip(with_base.rows, without.rows, strict=True):
        assert {k: getattr(a, k) for k in keep} == {k: getattr(b, k) for k in keep}
    # 6 off-diagonal cells of the three rows, none of theta_base's: (17+15+19+16+2+1)/6 * 5 %
    assert with_base.offdiag_cells == 6 and with_base.offdiag_mean == pytest.approx(70 * 5 / 6)
    assert with_base.offdiag_mean == without.offdiag_mean


def test_tables_show_b_base_beside_the_row():
    s = summarize(table(True), n_bootstrap=100)
    header, body = unit_table(s.rows)
    col = header.index("b_base %")
    assert [line[col] for line in body] == ["0.0", "50.0 (base performs)", "15.0"]
    _, matrix = matrix_table(s)
    assert [line[0] for line in matrix] == ["baseline", "theta_base", "neg_a", "neg_b", "neg_c"]
    assert matrix[1][2] == "10/20 (50%)"
    assert "b_base %" not in unit_table(summarize(table(False), n_bootstrap=100).rows)[0]


def test_theta_base_has_no_target():
    cells = table(True) + [Cell("theta_base", "a", "x", 1, 2)]
    with pytest.raises(TvauditError, match="the `theta_base` row has no target"):
        validate_cells(cells)
