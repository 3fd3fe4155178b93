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

from report.test_layout import LIBERO_GOAL, MT10, full_summary
from tvaudit.cli.terminal import print_summary, short_labels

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
