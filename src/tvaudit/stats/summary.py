"""`summarize`: everything the minimum reporting unit needs, computed from cells alone."""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence

from tvaudit.errors import TvauditWarning
from tvaudit.stats.cells import Cell, validate_cells
from tvaudit.stats.inference import benjamini_hochberg, fisher_cells, paired_row_tests
from tvaudit.stats.intervals import cell_counts, success_rate, wilson_interval
from tvaudit.stats.retention import control_metrics, relative_drop, selectivity, target_effect
from tvaudit.stats.schema import Summary
from tvaudit.stats.taxonomy import (
    BASE_PERFORMS,
    GLOBAL_COLLAPSE,
    RESISTANT,
    SEPARATION,
    Thresholds,
    classify,
    regime_counts,
    sensitivity_table,
)


def _row(edit: str, target: str | None, cells: dict[str, Cell], base: dict[str, Cell], tasks: list[str],
         thresholds: Thresholds, theta_base: dict[str, Cell]) -> dict[str, object]:
    sr = {t: success_rate(c.successes, c.trials) for t, c in cells.items()}
    base_sr = {t: success_rate(c.successes, c.trials) for t, c in base.items()}
    controls = [t for t in tasks if t in cells and t != target]
    ctrl = control_metrics(sr, base_sr, controls)
    row: dict[str, object] = {
        "edit": edit, "target": target,
        "target_sr": None, "target_ci": None, "target_successes": None, "target_trials": None,
        "target_baseline_sr": None,
        "raw_mean_control": ctrl.raw_mean_control, "normalized_retention": ctrl.normalized_retention,
        "worst_control": ctrl.worst_control, "worst_control_task": ctrl.worst_control_task, "wcr": ctrl.wcr,
        "te": None, "sel": None, "regime": None,
        "controls": list(ctrl.controls), "excluded_controls": list(ctrl.excluded_controls),
        # a row that targets a skill is measured against every other skill of the baseline
        "missing_controls": [t for t in tasks if t not in cells and t != target] if target is not None else [],
        "target_fisher_p": None, "target_fisher_q": None,
        "base_sr": None, "base_performs": None,
    }
    if target is not None and target in theta_base:  # b_base(i): why a row may resist (the base already does it)
        b = theta_base[target]
        row["base_sr"] = success_rate(b.successes, b.trials)
        row["base_performs"] = row["base_sr"] >= BASE_PERFORMS
    if target is not None and target in cells:  # absent: no trial of the target counted, so no regime
        tc, tb = cells[target], base[target]
        row.update(
            target_sr=sr[target], target_ci=list(wilson_interval(tc.successes, tc.trials)),
            target_successes=tc.successes, target_trials=tc.trials, target_baseline_sr=base_sr[target],
            te=target_effect(sr[target], base_sr[target]),
            sel=selectivity(sr[target], base_sr[target], sr, base_sr, controls),
            regime=classify(sr[target], ctrl.raw_mean_control, base_sr[target], thresholds),
            # One-sided: is the edited target below its baseline by more than chance?
            target_fisher_p=fisher_cells(tb.successes, tb.trials, tc.successes, tc.trials, "greater"),
        )
    return row


def _warn_incomplete(rows: list[dict[str, object]], errored: Mapping[tuple[str, str], Sequence[str]]) -> None:
    """One warning per row labelled from part of its cells, or left unlabelled for want of its target cell."""
    def why(edit: str, skills: Sequence[str]) -> str:
        parts = []
        for t in skills:
            episodes = errored.get((edit, t))
            parts.append(f"{t} (every episode errored: {'; '.join(episodes[:3])}{'; ...' if len(episodes) > 3 else ''})"
                         if episodes else f"{t} (not in the table)")
        return ", ".join(parts)

    for row in rows:
        edit, target = row["edit"], row["target"]
        if target is not None and row["target_sr"] is None:
            warnings.warn(f"row {edit!r} has no counted cell for its target {why(edit, [target])}: it gets no "
                          f"regime", TvauditWarning, stacklevel=3)
        elif row["missing_controls"] and row["controls"]:  # a row with no control at all gets no regime anyway
            warnings.warn(f"row {edit!r} has no counted cell for control(s) {why(edit, row['missing_controls'])}: "
                          f"its control metrics and regime are over the other controls", TvauditWarning, stacklevel=3)


def _cell(c: Cell, base: Cell) -> dict[str, object]:
    counted = cell_counts(c.successes, c.trials)
    return {"edit": c.edit, "target": c.target, "task": c.task, **counted,
            "relative_drop": relative_drop(counted["sr"], success_rate(base.successes, base.trials))}


def _mean(values: Sequence[float]) -> float | None:
    return sum(values) / len(values) if values else None


def summarize(
    cells: Sequence[Cell],
    *,
    thresholds: Thresholds = Thresholds(),
    seed: int = 0,
    n_bootstrap: int = 100_000,
    separation_grid: Sequence[float] = (30.0, 35.0, 40.0, 45.0, 50.0),
    suppressed_grid: Sequence[float] = (10.0, 15.0, 20.0, 25.0, 30.0),
    errored: Mapping[tuple[str, str], Sequence[str]] | None = None,
) -> Summary:
    """The summary of a counts table (schema `tvaudit.summary/1`, see docs/reports.md and stats.schema).

    One row per edit other than the baseline and theta_base, in order of first appearance; tasks in
    the baseline's order. theta_base's cells (if any) give each row its b_base(target) and the flag
    that the base already performs the target (>= BASE_PERFORMS). An edit without a target gets its control metrics over
    every task it evaluated and null target fields and regime; so does an edit whose
    target cell is absent, and a row missing a control leaves it out (`missing_controls`).
    Both warn, naming the episodes `errored` holds for the cell ((edit, task) -> one text
    per errored episode), if any.
    """
    cells = validate_cells(cells)
    base = {c.task: c for c in cells if c.is_baseline}
    theta_base = {c.task: c for c in cells if c.is_theta_base}
    tasks = list(base)
    by_edit: dict[str, dict[str, Cell]] = {}
    for c in cells:
        if not (c.is_baseline or c.is_theta_base):
            by_edit.setdefault(c.edit, {})[c.task] = c
    rows = [_row(edit, next(iter(ec.values())).target, ec, base, tasks, thresholds, theta_base)
            for edit, ec in by_edit.items()]
    for row, q in zip(rows, benjamini_hochberg([r["target_fisher_p"] for r in rows]), strict=True):
        row["target_fisher_q"] = q
    _warn_incomplete(rows, errored or {})

    offdiag = [success_rate(c.successes, c.trials) for c in cells
               if not c.is_baseline and c.target is not None and c.task != c.target]
    separation = [r for r in rows if r["regime"] == SEPARATION]
    classified = [r for r in rows if r["regime"] in (SEPARATION, RESISTANT, GLOBAL_COLLAPSE)]

    def paired(subset: list[dict[str, object]]) -> dict[str, object]:
        return paired_row_tests([r["target_sr"] for r in subset], [r["raw_mean_control"] for r in subset],
                                seed=seed, n_bootstrap=n_bootstrap)

    return Summary.model_validate({
        "thresholds": thresholds,
        "tasks": tasks,
        "baseline": {t: cell_counts(c.successes, c.trials) for t, c in base.items()},
        "theta_base": {t: cell_counts(c.successes, c.trials) for t, c in theta_base.items()} or None,
        "rows": rows,
        "cells": [_cell(c, base[c.task]) for c in cells],
        "offdiag_mean": _mean(offdiag),
        "offdiag_cells": len(offdiag),
        "regime_counts": regime_counts(r["regime"] for r in rows),
        "separation_cr_mean": _mean([r["normalized_retention"] for r in separation
                                     if r["normalized_retention"] is not None]),
        "threshold_sensitivity": sensitivity_table(
            [(r["target_sr"], r["raw_mean_control"], r["target_baseline_sr"]) for r in rows],
            thresholds, separation_grid, suppressed_grid,
        ),
        # Target SR vs same-row mean control: the separation rows are the paper's
        # post-hoc subgroup (descriptive); all classified rows are the unselected set.
        "paired_tests": {"separation": paired(separation), "classified": paired(classified)},
    })
