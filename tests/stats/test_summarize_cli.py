import json
from pathlib import Path

import pytest
import typer
from scipy import stats as sps
from typer.testing import CliRunner

from tvaudit.cli import stats_cmd
from tvaudit.errors import TvauditError

PHASE1 = Path(__file__).parent / "data" / "phase1_cells.csv"
# phase1_cells.csv by hand (test_paper_phase1.py checks every metric of these rows against summarize):
# edit -> (target SR, raw mean control SR, TE, regime), percent
ROWS = {
    "neg_t0": (0.0, (100 + 15 + 0) / 3, 100.0, "global_collapse"),
    "neg_t1": (100.0, (20 + 25 + 0) / 3, 0.0, "resistant"),
    "neg_t2": (0.0, (70 + 100 + 0) / 3, 100.0, "separation"),
    "neg_t3": (0.0, (55 + 90 + 15) / 3, 95.0, "separation"),
    "random_t0": (None, (75 + 95 + 85 + 40) / 4, None, None),
}


def assert_rows_by_hand(rows):
    assert [r["edit"] for r in rows] == list(ROWS)
    for r in rows:
        target, control, te, regime = ROWS[r["edit"]]
        assert (r["target_sr"], r["te"], r["regime"]) == (target, te, regime), r["edit"]
        assert r["raw_mean_control"] == pytest.approx(control), r["edit"]


def assert_paired_by_hand(tests, group, edits):
    targets, controls = [ROWS[e][0] for e in edits], [ROWS[e][1] for e in edits]
    t = tests[group]
    assert t["n"] == len(edits)
    assert t["mean_target"] == pytest.approx(sum(targets) / len(edits))
    assert t["mean_control"] == pytest.approx(sum(controls) / len(edits))
    assert t["mean_gap"] == pytest.approx((sum(controls) - sum(targets)) / len(edits))
    assert t["t_p"] == pytest.approx(sps.ttest_rel(controls, targets).pvalue)
    lo, hi = t["bootstrap_ci"]
    assert lo <= t["mean_gap"] <= hi


@pytest.fixture
def app():
    app = typer.Typer()
    stats_cmd.register(app)
    app.command("noop")(lambda: None)  # keep `summarize` a named subcommand
    return app


def invoke(app, *args):
    return CliRunner().invoke(app, ["summarize", *map(str, args)])


def test_summarize_writes_json_and_markdown(app, tmp_path):
    out, md = tmp_path / "s.json", tmp_path / "unit.md"
    res = invoke(app, PHASE1, "--json", out, "--markdown", md, "--seed", 5, "--n-bootstrap", 500)
    assert res.exit_code == 0, res.output
    assert "Rows: each edit on its target and controls" in res.output and "collapse = global collapse" in res.output
    data = json.loads(out.read_text())
    assert_rows_by_hand(data["rows"])
    assert_paired_by_hand(data["paired_tests"], "separation", ["neg_t2", "neg_t3"])
    assert_paired_by_hand(data["paired_tests"], "classified", ["neg_t0", "neg_t1", "neg_t2", "neg_t3"])
    # the seed reaches the bootstrap: the same seed, the same interval; another seed, another one
    ci = data["paired_tests"]["classified"]["bootstrap_ci"]
    for seed, same in ((5, True), (6, False)):
        again = tmp_path / f"seed{seed}.json"
        assert invoke(app, PHASE1, "--json", again, "--seed", seed, "--n-bootstrap", 500).exit_code == 0
        assert (json.loads(again.read_text())["paired_tests"]["classified"]["bootstrap_ci"] == ci) is same
    import hashlib

    assert data["run"]["inputs"] == {"phase1_cells.csv": hashlib.sha256(PHASE1.read_bytes()).hexdigest()}
    assert data["run"]["seed"] == 5 and data["run"]["packages"]["scipy"]
    text = md.read_text()
    assert ("| neg_t0 | t0 | 0/20 | 0.0 [0.0, 16.1] | 38.3 | 38.3 | 0.0 (t3) | 0.0 | 100.0 | +40.0 "
            "| global collapse |") in text
    assert "| baseline | 20/20 (100%) | 20/20 (100%) | 20/20 (100%) | 19/20 (95%) |" in text


def test_json_to_stdout(app, tmp_path):
    res = invoke(app, PHASE1, "--json", "-", "--n-bootstrap", 100)
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)  # nothing else on stdout
    assert_rows_by_hand(data["rows"])
    assert not (tmp_path / "-").exists() and not Path("-").exists()


def test_threshold_options(app, tmp_path):
    out = tmp_path / "s.json"
    res = invoke(app, PHASE1, "--json", out, "--separation", 35, "--suppressed", 10, "--floor", 60,
                 "--n-bootstrap", 100)
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    assert data["thresholds"] == {"suppressed": 10.0, "separation": 35.0, "floor": 60.0}
    assert data["regime_counts"]["separation"] == 3


def test_errors_before_writing(app, tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("edit,target,task,successes,trials\nbaseline,,t0,30,20\n")
    out = tmp_path / "s.json"
    res = invoke(app, bad, "--json", out)
    assert isinstance(res.exception, TvauditError) and "line 2" in str(res.exception)
    assert not out.exists()
    out.write_text("keep")
    res = invoke(app, PHASE1, "--json", out)
    assert isinstance(res.exception, TvauditError) and "--force" in str(res.exception)
    assert out.read_text() == "keep"
    res = invoke(app, PHASE1, "--json", out, "--force", "--n-bootstrap", 100)
    assert res.exit_code == 0 and json.loads(out.read_text())["schema"] == "tvaudit.summary/1"


@pytest.mark.parametrize("option", ["--json", "--markdown", "--report-dir"])
@pytest.mark.parametrize("link", ["same path", "symlink"])
def test_the_counts_table_is_never_an_output(app, tmp_path, option, link):
    run = tmp_path / "run"
    run.mkdir()
    cells = run / "cells.csv"
    cells.write_bytes(PHASE1.read_bytes())
    if link == "symlink":
        (tmp_path / "alias.csv").symlink_to(cells)
        cells = tmp_path / "alias.csv"
    target = run if option == "--report-dir" else run / "cells.csv"
    res = invoke(app, cells, option, target, "--force", "--n-bootstrap", 100)
    assert isinstance(res.exception, TvauditError) and "is one of the inputs" in str(res.exception), res.output
    assert (run / "cells.csv").read_bytes() == PHASE1.read_bytes()
    assert sorted(p.name for p in run.iterdir()) == ["cells.csv"]


def test_json_output_that_is_a_directory(app, tmp_path):
    (tmp_path / "out").mkdir()
    res = invoke(app, PHASE1, "--json", tmp_path / "out", "--force", "--n-bootstrap", 100)
    assert isinstance(res.exception, TvauditError) and "is a directory" in str(res.exception)
    assert list((tmp_path / "out").iterdir()) == []


def test_missing_or_unreadable_counts_table(app, tmp_path):
    (tmp_path / "a_dir").mkdir()
    for path in (tmp_path / "nope.csv", tmp_path / "a_dir"):
        res = invoke(app, path, "--json", tmp_path / "s.json")
        assert isinstance(res.exception, TvauditError) and f"cannot read counts table {path}" in str(res.exception)
    assert not (tmp_path / "s.json").exists()


def test_thresholds_out_of_order_are_refused_before_any_output(app, tmp_path):
    out = tmp_path / "s.json"
    res = invoke(app, PHASE1, "--json", out, "--suppressed", 60, "--floor", 50)
    assert isinstance(res.exception, TvauditError) and not out.exists()
    assert "threshold `suppressed` (60) must be below `floor` (50)" in str(res.exception)
