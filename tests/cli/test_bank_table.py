"""`tvaudit bank eval`'s table reads at 80 columns like the audit summary: no line wider than the console,
nothing cut with an ellipsis, every skill named in full or by a distinct label that the legend resolves,
every model's x/n and interval in its cell."""

import io
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import pytest
from rich.console import Console

from tvaudit.cli import bank_cmd
from tvaudit.cli.bank_cmd import print_eval

BUTTON = ["button-press-topdown", "button-press-topdown-wall", "button-press", "button-press-wall"]
MT10 = ["reach", "push", "pick-place", "door-open", "drawer-open", "drawer-close", "button-press-topdown",
        "peg-insert-side", "window-open", "window-close"]
MODELS = ("goal", "base", "expert")
TITLE = "button-discrete-multitask-0123456789ab: init indices 0-19, max 300 steps"


@dataclass(frozen=True)
class EvalRow:
    """The fields of `tvaudit.bank.EvalRow` the table reads (built here by hand: no bank is trained)."""
    model: str
    skill: str
    successes: int
    trials: int
    ci: tuple[float, float]  # percent
    mean_steps: float
    max_steps: int


def wilson(x, n, z=1.959963984540054):
    """The 95% Wilson score interval, written out (not the code under test's statsmodels call)."""
    p = x / n
    mid, half = (p + z * z / (2 * n)), z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (mid - half) / (1 + z * z / n), (mid + half) / (1 + z * z / n)


def rows_for(skills, trials):
    """Hand-made rows: every count from 0 to n appears somewhere, so the widest cells are in the table."""
    rows = []
    for j, model in enumerate(MODELS):
        for i, skill in enumerate(skills):
            x = (7 * i + 3 * j + (trials if i == j else 0)) % (trials + 1)
            rows.append(EvalRow(model, skill, x, trials, tuple(100 * b for b in wilson(x, trials)), 120.0, 300))
    return rows


def render(rows, skills, width):
    buf = io.StringIO()
    print_eval(rows, skills, TITLE, Console(file=buf, width=width, force_terminal=False, color_system=None))
    return buf.getvalue()


def table_labels(text):
    """The first column under the header rule, down to the mean row (a folded row's second line starts blank)."""
    lines = text.splitlines()
    rule = next(i for i, line in enumerate(lines) if line.strip() and set(line.strip()) <= {"─"})
    body = [line for line in lines[rule + 1:] if line[:1].strip()]
    return [line.split()[0] for line in body[:[line.split()[0] for line in body].index("mean")]]


@pytest.mark.parametrize("skills", [BUTTON, MT10], ids=["button", "mt10"])
@pytest.mark.parametrize("trials", [20, 100])
@pytest.mark.parametrize("width", [40, 60, 80, 120])
def test_bank_table_fits_and_names_every_skill(skills, trials, width):
    rows = rows_for(skills, trials)
    text = render(rows, skills, width)
    flat = re.sub(r"\s+", " ", text)
    assert "…" not in text and max(map(len, text.splitlines())) <= width
    labels = table_labels(text)
    assert len(set(labels)) == len(skills)
    for label, name in zip(labels, skills, strict=True):  # the name itself, or a legend entry naming it
        assert label == name or f"{label} = {name}" in flat
    for r in rows:  # every cell whole: x/n and the interval in percent
        lo, hi = wilson(r.successes, r.trials)
        assert re.search(rf"(^|\s){r.successes}/{r.trials}\s", text) and f"[{100 * lo:.0f}, {100 * hi:.0f}]" in text
    means = [f"{100 * sum(r.successes / r.trials for r in rows if r.model == m) / len(skills):.1f}%" for m in MODELS]
    assert next(line for line in text.splitlines() if line.startswith("mean")).split()[1:] == means


def test_button_suite_keeps_full_names_at_80_columns():
    text = render(rows_for(BUTTON, 20), BUTTON, 80)
    assert table_labels(text) == BUTTON and "labels:" not in text


def test_folds_in_order_as_the_width_shrinks():
    rows = rows_for(BUTTON, 20)
    assert "20/20 100% [84, 100]" in render(rows, BUTTON, 120)  # the rate where there is room
    assert "20/20 [84, 100]" in render(rows, BUTTON, 80)  # x/n says it
    narrow = render(rows_for(BUTTON, 100), BUTTON, 40)  # abbreviated, the interval under x/n
    assert "labels:" in narrow and not re.search(r"\d/100 \[", narrow) and max(map(len, narrow.splitlines())) <= 40


def test_command_prints_the_fitted_table(monkeypatch, capsys):
    """`bank eval` itself (its bank and rollouts stubbed) prints the same table at the console's 80 columns."""
    rows = rows_for(BUTTON, 20)
    bank = SimpleNamespace(root=Path("button-discrete-multitask-0123456789ab"), skills=BUTTON)
    monkeypatch.setattr(bank_cmd, "_bank", lambda *a: bank)
    # the command imports evaluate_bank from tvaudit.bank when it runs: a stand-in module, so no torch loads
    monkeypatch.setitem(sys.modules, "tvaudit.bank", SimpleNamespace(evaluate_bank=lambda b, indices, log=None: rows))
    monkeypatch.setenv("COLUMNS", "80")
    bank_cmd.evaluate(suite="button", head="discrete", goal="multitask", config="default", bank_dir=None,
                      indices="0-19", json_out=None)
    out = capsys.readouterr().out
    table = render(rows, BUTTON, 80)
    assert out.startswith(table) and max(map(len, out.splitlines())) <= 80
    # then the naive check: theta_base's rows are 3, 9, 17 and 3 of 20, so the second and third skills are above 20 %
    assert " ".join(out[len(table):].split()) == (f"theta_base is NOT task-naive on: {BUTTON[1]}, {BUTTON[2]} (above "
                                                  "20%); an audit shows b_base beside their rows")
