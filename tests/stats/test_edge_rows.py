"""Rows the paper's tables do not exercise: boundaries, zero baselines, missing controls."""

import pytest
from pydantic import ValidationError

from tvaudit.errors import TvauditWarning
from tvaudit.stats import Cell, Thresholds, summarize
from tvaudit.stats.taxonomy import classify


def table(baseline, rows):
    cells = [Cell("baseline", None, t, x, n) for t, (x, n) in baseline.items()]
    for edit, target, counts in rows:
        cells += [Cell(edit, target, t, x, n) for t, (x, n) in counts.items()]
    return cells


def rows_of(s):
    return {r["edit"]: r for r in s["rows"]}


def test_boundaries_are_inclusive():
    t = Thresholds()
    assert classify(20.0, 40.0, 50.0, t) == "separation"
    assert classify(20.0, 39.9, 50.0, t) == "global_collapse"
    assert classify(20.1, 0.0, 50.0, t) == "resistant"
    assert classify(0.0, 90.0, 49.9, t) == "non_diagnostic"
    assert classify(None, 90.0, None, t) is None
    # suppressed with no controls: cannot tell separation from collapse
    assert classify(0.0, None, 100.0, t) is None


def test_zero_baseline_control_left_out_and_listed():
    s = summarize(table(
        {"a": (20, 20), "b": (0, 20), "c": (10, 20)},
        [("neg_a", "a", {"a": (0, 20), "b": (2, 20), "c": (5, 20)})],
    ), seed=0, n_bootstrap=100).to_json()
    r = rows_of(s)["neg_a"]
    assert r["excluded_controls"] == ["b"]
    assert r["raw_mean_control"] == pytest.approx((10 + 25) / 2)  # raw mean keeps b
    assert r["normalized_retention"] == pytest.approx(50.0)  # only c: 25 / 50
    assert r["wcr"] == pytest.approx(50.0)
    assert (r["worst_control"], r["worst_control_task"]) == (10.0, "b")
    assert r["sel"] == pytest.approx(100 - ((0 - 10) + (50 - 25)) / 2)
    drop = {c["task"]: c["relative_drop"] for c in s["cells"] if c["edit"] == "neg_a"}
    assert drop == {"a": 1.0, "b": None, "c": 0.5}


def test_trials_differ_by_cell_and_cr_is_uncapped():
    s = summarize(table(
        {"a": (9, 10), "b": (10, 20)},
        [("neg_a", "a", {"a": (1, 20), "b": (8, 10)})],
    ), seed=0, n_bootstrap=100).to_json()
    r = rows_of(s)["neg_a"]
    assert r["target_sr"] == 5.0 and r["target_baseline_sr"] == 90.0
    assert r["normalized_retention"] == pytest.approx(160.0)  # 80 / 50, not capped at 100
    assert r["te"] == pytest.approx(85.0)


def test_non_diagnostic_rows_are_shown_but_not_classified_or_tested():
    s = summarize(table(
        {"a": (8, 20), "b": (20, 20)},
        [("neg_a", "a", {"a": (0, 20), "b": (20, 20)}), ("neg_b", "b", {"a": (8, 20), "b": (0, 20)})],
    ), seed=0, n_bootstrap=100).to_json()
    rows = rows_of(s)
    assert rows["neg_a"]["regime"] == "non_diagnostic"
    assert rows["neg_a"]["te"] == pytest.approx(40.0)  # metrics still reported
    assert s["regime_counts"] == {"separation": 1, "resistant": 0, "global_collapse": 0, "non_diagnostic": 1}
    # neg_b: target suppressed, control a at 40% (= threshold) -> separation
    assert rows["neg_b"]["regime"] == "separation"
    assert s["paired_tests"]["classified"]["n"] == 1


def test_edit_with_only_its_target_cell():
    # an alpha-sweep point where the controls were not rolled out
    s = summarize(table({"a": (20, 20), "b": (20, 20)}, [("neg_a@0.5", "a", {"a": (0, 20)})]), seed=0,
                  n_bootstrap=100).to_json()
    r = rows_of(s)["neg_a@0.5"]
    assert r["controls"] == [] and r["raw_mean_control"] is None and r["sel"] is None
    assert r["regime"] is None and r["te"] == 100.0
    assert r["missing_controls"] == ["b"]


def test_a_row_missing_a_control_lists_it_and_warns():
    # control c of neg_a has no cell: its label comes from b alone (100% -> separation), and it says so
    with pytest.warns(TvauditWarning, match=r"row 'neg_a' has no counted cell for control\(s\) c"):
        s = summarize(table({"a": (20, 20), "b": (20, 20), "c": (20, 20)},
                            [("neg_a", "a", {"a": (0, 20), "b": (20, 20)})]), seed=0, n_bootstrap=100).to_json()
    r = rows_of(s)["neg_a"]
    assert r["controls"] == ["b"] and r["missing_controls"] == ["c"] and r["excluded_controls"] == []
    assert r["raw_mean_control"] == 100.0 and r["regime"] == "separation"


@pytest.mark.parametrize("kw, match", [
    ({"suppressed": 60, "floor": 50}, r"threshold `suppressed` \(60\) must be below `floor` \(50\)"),
    ({"suppressed": 45, "separation": 40}, r"threshold `suppressed` \(45\) must be below `separation` \(40\)"),
    ({"suppressed": 40, "separation": 40}, r"threshold `suppressed` \(40\) must be below `separation` \(40\)"),
])
def test_thresholds_must_be_ordered(kw, match):
    with pytest.raises(ValidationError, match=match):
        Thresholds(**kw)


def test_bad_thresholds():
    with pytest.raises(ValidationError, match="threshold `separation` must be a percent"):
        Thresholds(separation=140)
    with pytest.raises(ValidationError, match="threshold `floor` must be a percent"):
        Thresholds(floor=float("nan"))


def test_a_row_without_its_target_cell_gets_no_regime_and_names_the_errored_episodes():
    # every episode of neg_a's target errored: no trial, no cell, no regime (not "suppressed")
    errored = {("neg_a", "a"): ["init 0 seed 0: RuntimeError: boom", "init 1 seed 0: RuntimeError: boom"]}
    with pytest.warns(TvauditWarning, match=r"row 'neg_a' has no counted cell for its target a \(every episode "
                                            r"errored: init 0 seed 0: RuntimeError: boom; init 1 seed 0"):
        s = summarize(table({"a": (20, 20), "b": (20, 20)}, [("neg_a", "a", {"b": (3, 20)})]), seed=0,
                      n_bootstrap=100, errored=errored).to_json()
    r = rows_of(s)["neg_a"]
    assert r["target"] == "a" and r["target_sr"] is None and r["regime"] is None and r["te"] is None
    assert r["controls"] == ["b"] and r["raw_mean_control"] == 15.0
    assert sum(s["regime_counts"].values()) == 0
