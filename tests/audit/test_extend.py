"""A changed plan on an existing run directory: refused with the diff and the way to extend; --extend
keeps every stored episode and rolls out only the new ones. And the CLI's fast defaults and --json."""

import json

from audit.test_audit import plan_dict
from audit.test_cli import cli, write_plan
from tvaudit.audit.plan import parse_plan
from tvaudit.cli.audit_cmd import demo_plan
from tvaudit.pipeline import default_executor
from tvaudit.rollout.store import ResultsStore


def count(run):
    with ResultsStore(run / "store.sqlite", read_only=True) as s:
        return s.count(), s.get_meta("plan"), s.get_meta("plan_history")


def test_plan_change_refused_with_a_diff_then_extended(tmp_path):
    run = tmp_path / "run"
    plan = write_plan(tmp_path, entries=[{"kind": "matrix"}], trials=5)
    cli("audit", plan, "--run-dir", run)
    n5, stored5, _ = count(run)
    assert n5 == (1 + 1 + 4) * 4 * 5  # baseline, theta_base, 4 rows; 4 skills, 5 trials
    plan = write_plan(tmp_path, entries=[{"kind": "matrix"}], trials=6)
    refused = cli("audit", plan, "--run-dir", run, check=False)
    assert refused.returncode == 2
    assert "holds a run of another plan:" in refused.stderr and "`trials`: 5 -> 6" in refused.stderr
    assert "--extend" in refused.stderr and count(run)[0] == n5
    out = cli("audit", plan, "--run-dir", run, "--extend", "--json")
    summary = json.loads(out.stdout)
    n6, stored6, history = count(run)
    assert n6 == (1 + 1 + 4) * 4 * 6  # only init index 5 was added
    assert {c["trials"] for c in summary["cells"]} == {6}
    assert history == [stored5] and stored6["trials"] == 6
    assert summary["run"]["plan_history"] == [stored5] and summary["run"]["episodes_stored"] == n6
    assert "extending" in out.stderr and "`trials`: 5 -> 6" in out.stderr
    cli("resume", run)  # the run's plan is now the extended one: nothing to do
    assert count(run)[0] == n6


def test_extend_with_nothing_to_roll_out_still_records_the_plan(tmp_path):
    run = tmp_path / "run"
    cli("audit", write_plan(tmp_path, entries=[{"kind": "matrix"}], trials=4), "--run-dir", run)
    n, before, _ = count(run)
    cli("audit", write_plan(tmp_path, entries=[{"kind": "matrix"}], trials=3), "--run-dir", run, "--extend")
    after = count(run)
    assert after[0] == n and after[1]["trials"] == 3 and after[2] == [before]


def test_the_json_flag_prints_summary_json_only(tmp_path):
    run = tmp_path / "run"
    out = cli("audit", write_plan(tmp_path, entries=[{"kind": "matrix"}], trials=2), "--run-dir", run, "--json")
    assert json.loads(out.stdout) == json.loads((run / "summary.json").read_text())
    assert "round 1" in out.stderr  # progress goes to stderr


def test_default_executor_is_the_demos(tmp_path):
    assert default_executor(demo_plan(False)) == "process" and default_executor(demo_plan(True)) == "process"
    assert default_executor(parse_plan(plan_dict(tmp_path))) == "local"  # a custom runtime, e.g. one served policy


def test_an_unknown_executor_writes_nothing(tmp_path):
    proc = cli("audit", write_plan(tmp_path, trials=2), "--run-dir", tmp_path / "run", "--executor", "lcoal",
               check=False)
    assert proc.returncode == 2 and "unknown executor 'lcoal'" in proc.stderr and not (tmp_path / "run").exists()
