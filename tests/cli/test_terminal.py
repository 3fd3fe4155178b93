"""The summary in a terminal: at 80 columns (and piped) every label is distinct, no cell is cut, and the
legend names every abbreviation; at 160 columns the full names show."""

import io
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from rich.console import Console

from report.test_layout import LIBERO_GOAL, MT10, full_summary, renamed
from tvaudit.cli.terminal import print_summary, short_labels
from tvaudit.stats import Cell, read_cells, summarize

DATA = Path(__file__).parents[1] / "stats" / "data"


def render(summary, width):
    buf = io.StringIO()
    print_summary(summary, Console(file=buf, width=width, force_terminal=False, color_system=None))
    return buf.getvalue()


ENDS = ("Held-out validation", "labels:", "x/n, SR:")


def row_labels(text, title):
    """The first column of the table under `title` (it ends where the next table, or the legend, begins)."""
    block = text.split(title, 1)[1].splitlines()
    rule = next(i for i, line in enumerate(block) if line.strip() and set(line.strip()) <= {"─", " "})
    rows = []
    for line in block[rule + 1:]:
        if line.startswith(ENDS):
            break
        rows.append(line.split()[0])
    return rows


@pytest.mark.parametrize("names", [MT10, LIBERO_GOAL], ids=["mt10", "libero"])
@pytest.mark.parametrize("width", [80, 100, 160])
def test_summary_fits_without_cut_cells(names, width):
    summary = full_summary(names)
    text = render(summary, width)
    assert "…" not in text
    assert max(map(len, text.splitlines())) <= width
    rows = row_labels(text, "Rows: each edit on its target and controls")
    held = row_labels(text, "Held-out validation at alpha*")
    assert len(rows) == 10 and len(set(rows)) == 10
    assert len(held) == len(summary.heldout) and set(held) <= set(rows)
    for label, name in zip(rows, names, strict=True):  # every label is the name or a legend entry names it
        assert label == name or f"{label} = {name}" in re.sub(r"\s+", " ", text)
    for r in summary.rows:  # every row's numbers are there, uncut
        assert f"{r.target_successes}/{r.target_trials}" in text


def test_full_names_at_160_columns():
    text = render(full_summary(MT10), 160)
    assert "labels:" not in text and "button-press-topdown" in text


def test_short_labels_are_distinct_and_fit():
    labels = short_labels(LIBERO_GOAL, 12)
    assert len(set(labels.values())) == 10 and all(len(v) <= 12 for v in labels.values())
    assert short_labels(["a-b", "a-c"], 10) == {"a-b": "a-b", "a-c": "a-c"}
    assert short_labels(["same-thing-one", "same-thing-two"], 3) == {"same-thing-one": "#1", "same-thing-two": "#2"}


def test_piped_output_reads_at_80_columns():
    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    proc = subprocess.run([sys.executable, "-c", "from tvaudit.cli import main; main()", "summarize",
                           str(DATA / "goal10_cells.csv"), "--n-bootstrap", "100"],
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "…" not in proc.stdout and max(map(len, proc.stdout.splitlines())) <= 80


def _e1_row(label, data, x, ctrl, cr, worst):
    return {"label": label, "data": data, "target": {"successes": x, "trials": 20}, "raw_mean_control": ctrl,
            "normalized_retention": cr, "worst_control": worst}


def test_removal_baselines_and_relearning_read_at_80_columns():
    s = full_summary(MT10).model_dump(mode="json", by_alias=True)
    s["e1"] = {"init_indices": list(range(20, 40)), "targets": {"peg-insert-side": {"rows": [
        _e1_row("baseline", None, 20, 99.4, 100.0, 95.0), _e1_row("negation@a0.5", "none", 0, 87.2, 87.7, 0.0),
        _e1_row("neggrad_plus@2000", "forget+retain", 0, 11.1, 11.1, 0.0),
        _e1_row("retrain", "full retrain", 18, None, None, None)]}}}
    s["relearn"] = {"target": "peg-insert-side", "steps": [0, 250, 2000], "starts": {
        "negated": {"curve": [{"k": 0, "successes": 0, "trials": 20}, {"k": 250, "successes": 17, "trials": 20},
                              {"k": 2000, "successes": 20, "trials": 20}]},
        "graddiff@2000": {"curve": [{"k": 0, "successes": 1, "trials": 20}]}}}
    text = render(type(full_summary(MT10)).model_validate(s), 80)
    assert max(map(len, text.splitlines())) <= 80 and "…" not in text
    lines = {line.split()[0]: line.split()[1:] for line in text.splitlines() if line.strip()}
    assert lines["negation@a0.5"] == ["0/20", "87", "88", "0", "none"]  # rounded to whole percent
    assert lines["neggrad_plus@2000"] == ["0/20", "11", "11", "0", "forget+retain"]
    assert lines["retrain"] == ["18/20", "-", "-", "-", "full", "retrain"]  # not measured: a dash, not 0
    assert lines["start"] == ["k=0", "k=250", "k=2000"]
    assert lines["negated"] == ["0/20", "17/20", "20/20"] and lines["graddiff@2000"] == ["1/20", "-", "-"]


def test_b_base_column_reads_at_80_columns():
    """theta_base's cells add a `base` column; a target the base performs (>= 50 %) is starred."""
    base = [(k % 2) * 20 if k < 6 else 2 for k in range(10)]  # 0, 20, 0, 20, 0, 20, then 2 of 20
    cells = renamed(read_cells(DATA / "goal10_cells.csv"), MT10) + [Cell("theta_base", None, t, x, 20)
                                                                    for t, x in zip(MT10, base, strict=True)]
    text = render(summarize(cells, n_bootstrap=100), 80)
    assert max(map(len, text.splitlines())) <= 80 and "…" not in text
    assert "base: theta_base's SR % on the target" in re.sub(r"\s+", " ", text)
    header = next(line.split() for line in text.splitlines() if line.split()[:2] == ["row", "x/n"])
    assert header[2:7] == ["SR", "%", "[95%", "CI]", "base"]
    rows = row_labels(text, "Rows: each edit on its target and controls")
    # label, x/n, "SR [lo, hi]" (three words), then base; the legend's "label = name" lines are shorter
    values = [w[5] for w in map(str.split, text.splitlines()) if len(w) > 9 and w[0] in rows]
    assert values == ["0", "100*", "0", "100*", "0", "100*", "10", "10", "10", "10"]
