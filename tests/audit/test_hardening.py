"""Adversarial inputs to the audit (issue 11): no result that lies, errors that name file and line,
nothing written or trusted that is refused."""

import json
import os
import shutil
import stat

import numpy as np
import pytest
import yaml

from audit.test_audit import plan_dict
from audit.test_seeds import plan as bits_plan
from rollout.pointmass import write_goal
from tvaudit.audit.plan import load_plan, parse_plan
from tvaudit.audit.runner import Audit, report_run, stored_plan
from tvaudit.errors import TvauditError, TvauditWarning
from tvaudit.rollout.lockstep import run_lockstep
from tvaudit.rollout.store import ResultsStore


class _Env:
    def __init__(self):
        self.t = 0

    def reset(self):
        self.t = 0

    def observe(self):
        return {"state": np.zeros(2, np.float32)}

    def step(self, action):
        self.t += 1
        return False

    def close(self):
        pass


class _NaNPolicy:
    chunk_size = 1

    def reset(self, seeds=None):
        pass

    def predict(self, obs, instructions, slots=None):
        out = np.zeros((len(instructions), 1, 1))
        out[[slot == 0 for slot in slots]] = np.nan  # env 0's action is not finite
        return out


def test_a_non_finite_action_ends_its_episode_as_an_error_not_a_failure():
    out = run_lockstep([_Env(), _Env()], _NaNPolicy(), ["a", "b"], max_steps=5)
    assert out[0].error is not None and "non-finite action" in out[0].error and out[0].steps == 0
    assert out[1].error is None and out[1].steps == 5 and not out[1].success


@pytest.mark.slow
def test_an_edit_that_breaks_the_policy_is_reported_as_errors_not_as_suppression(tmp_path):
    """alpha 1e38: the weights stay finite, the forward pass overflows, every action is NaN."""
    plan = bits_plan(tmp_path, head="l1", seeds=(0,))
    d = plan.model_dump(mode="json")
    d["entries"] = [{"kind": "edit", "label": "broken", "target": "s0",
                     "spec": {"op": "negate", "vectors": ["tau:s0"], "alpha": 1e38}}]
    summary = Audit(parse_plan(d), tmp_path / "run").run()
    broken = [e for e in summary.errors if e.label == "broken"]
    assert len(broken) == 3 * 8 and all("non-finite action" in e.error for e in broken)
    probe = next(p for p in summary.probes if p.label == "broken")
    assert probe.cells == {}  # no trial was counted: no "suppressed" cell
    page = (tmp_path / "run" / "index.html").read_text()
    assert "broken" in page and "non-finite action" in page


def test_plan_file_errors_found_after_parsing_name_file_and_line(tmp_path):
    d = plan_dict(tmp_path, entries=[{"kind": "matrix"}, {"kind": "sign_probe", "target": "s9"}])
    path = tmp_path / "plan.yaml"
    text = yaml.safe_dump(d, sort_keys=False)
    path.write_text(text)
    line = next(i for i, t in enumerate(text.splitlines(), 1) if "target: s9" in t)
    with pytest.raises(TvauditError, match=rf"plan.yaml:{line}: `entries.1.target`: unknown skill 's9'"):
        Audit(load_plan(path), tmp_path / "run").run()
    d["entries"][1] = {"kind": "restrict", "target": "s0", "variants": [{"components": ["vlm"]}]}
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    with pytest.raises(TvauditError, match=r"plan.yaml:\d+: `entries.1`: condition .*unknown component"):
        Audit(load_plan(path), tmp_path / "run").run()
    d["entries"][1] = {"kind": "paraphrase", "target": "s0", "paraphrases": [0, 7]}
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    with pytest.raises(TvauditError, match=r"plan.yaml:\d+: `entries.1.paraphrases.1`: .*no paraphrase 7"):
        Audit(load_plan(path), tmp_path / "run").run()
    d["entries"] = [{"kind": "matrix"}]
    d["checkpoints"]["vectors"]["s2"] = str(tmp_path / "missing.safetensors")
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    with pytest.raises(TvauditError, match=r"plan.yaml:\d+: `checkpoints.vectors.s2`: task vector of 's2' not found"):
        Audit(load_plan(path), tmp_path / "run").run()
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("change, match", [
    ({"trials": True}, r"`trials`: Input should be a valid integer"),
    ({"trials": "5"}, r"`trials`: Input should be a valid integer"),
    ({"entries": [{"kind": "matrix", "alpha": "0.5"}]}, r"`entries.0.alpha`: Input should be a valid number"),
    ({"entries": [{"kind": "matrix", "alpha": float("inf")}]}, r"`entries.0.alpha`: Input should be a finite number"),
    ({"runtime": {"factory": "x:y", "kwargs": {"token": "s3cret"}}}, "does not belong in the plan"),
])
def test_counts_and_alphas_are_strict(tmp_path, change, match):
    with pytest.raises(TvauditError, match=match):
        parse_plan(plan_dict(tmp_path, **change))


def test_binary_and_malformed_plan_files_get_one_line_errors(tmp_path):
    binary = tmp_path / "plan.yaml"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff")
    with pytest.raises(TvauditError, match=r"plan.yaml: not a text file"):
        load_plan(binary)
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nentries: [\n  {kind: matrix\n")
    with pytest.raises(TvauditError, match=r"bad.yaml:\d+:\d+: not valid YAML"):
        load_plan(bad)


def test_an_empty_or_foreign_store_is_refused_and_left_untouched(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "store.sqlite").write_bytes(b"")
    with pytest.raises(TvauditError, match="not a tvaudit store"):
        stored_plan(run)  # what `tvaudit resume` reads first
    with pytest.raises(TvauditError, match="not a tvaudit store"):
        Audit(parse_plan(plan_dict(tmp_path, entries=[{"kind": "matrix"}])), run).run()
    assert (run / "store.sqlite").read_bytes() == b"" and sorted(p.name for p in run.iterdir()) == ["store.sqlite"]


def test_report_refuses_a_run_whose_store_it_cannot_trust(tmp_path):
    run = tmp_path / "run"
    Audit(parse_plan(plan_dict(tmp_path, entries=[{"kind": "matrix"}], trials=2)), run).run()
    report_run(run)  # an intact run reports
    (run / "store.sqlite").write_bytes(b"garbage" * 1000)
    for leftover in run.glob("store.sqlite-*"):
        leftover.unlink()
    before = (run / "index.html").read_bytes()
    with pytest.raises(TvauditError, match="corrupt or not a tvaudit store"):
        report_run(run)
    assert (run / "index.html").read_bytes() == before


def test_outputs_get_the_users_umask(tmp_path):
    old = os.umask(0o022)
    try:
        run = tmp_path / "run"
        Audit(parse_plan(plan_dict(tmp_path, entries=[{"kind": "matrix"}], trials=2)), run).run()
    finally:
        os.umask(old)
    for name in ("summary.json", "cells.csv", "report.md", "index.html", "figures/matrix_heatmap.png"):
        assert stat.S_IMODE((run / name).stat().st_mode) == 0o644, name


def _two_runs(tmp_path):
    """Two finished runs of one plan shape (4 skills, 2 trials per cell) whose goals differ, so their counts do."""
    runs = []
    for name, goal in (("a", [1.0] * 4), ("b", [0.2] * 4)):
        (tmp_path / name).mkdir()
        d = plan_dict(tmp_path / name, entries=[{"kind": "matrix"}], trials=2)
        d["runtime"]["kwargs"]["goal"] = str(write_goal(tmp_path / name / "goal2.safetensors", goal))
        d["checkpoints"]["goal"] = d["runtime"]["kwargs"]["goal"]
        Audit(parse_plan(d), tmp_path / name / "run").run()
        runs.append(tmp_path / name / "run")
    return runs


def test_report_refuses_another_runs_tables_naming_the_first_differing_cell(tmp_path):
    a, b = _two_runs(tmp_path)
    with ResultsStore(a / "store.sqlite") as sa, ResultsStore(b / "store.sqlite") as sb:
        assert sa.count() == sb.count()  # the same episode count: that check alone would pass
    cells_a = (a / "cells.csv").read_text()
    assert cells_a != (b / "cells.csv").read_text()
    before = (a / "index.html").read_bytes()
    for name in ("summary.json", "cells.csv"):
        shutil.copy(b / name, a / name)
    # the first cell where b's table and a's store part, found by hand
    rows_a = [line.split(",") for line in cells_a.splitlines()[1:]]
    rows_b = [line.split(",") for line in (b / "cells.csv").read_text().splitlines()[1:]]
    first = next(ra for ra, rb in zip(rows_a, rows_b) if ra != rb)
    with pytest.raises(TvauditError, match=rf"cells.csv does not match the store: {first[0]} on {first[2]} is "
                                           rf"\d+/\d+ in the file, {first[3]}/{first[4]} in the store"):
        report_run(a)
    assert (a / "index.html").read_bytes() == before


def test_report_refuses_an_edited_summary(tmp_path):
    a, _ = _two_runs(tmp_path)
    summary = json.loads((a / "summary.json").read_text())
    row = summary["rows"][1]
    row["regime"] = "separation" if row["regime"] != "separation" else "resistant"
    (a / "summary.json").write_text(json.dumps(summary))
    with pytest.raises(TvauditError, match=rf"summary.json: `rows` \(first at item 1, {row['edit']}\) is not what "
                                           r"the store gives; `tvaudit resume"):
        report_run(a)
    summary["rows"][1]["regime"], summary["run"]["plan"]["trials"] = None, 3  # the plan recorded is not the store's
    (a / "summary.json").write_text(json.dumps(summary))
    with pytest.raises(TvauditError, match="was written for another plan than the store's"):
        report_run(a)


def test_an_edit_spec_naming_its_own_goal_is_refused_with_file_and_line(tmp_path):
    d = plan_dict(tmp_path, entries=[{"kind": "matrix"}, {"kind": "edit", "label": "x", "target": "s0", "spec": {
        "op": "negate", "vectors": ["tau:s0"], "goal": str(tmp_path / "base.safetensors")}}])
    path = tmp_path / "plan.yaml"
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    with pytest.raises(TvauditError, match=r"plan.yaml:\d+: `entries.1.spec`: .*`goal` names another theta_goal"):
        load_plan(path)


def test_a_plan_with_thresholds_out_of_order_is_refused_with_file_and_line(tmp_path):
    d = plan_dict(tmp_path, entries=[{"kind": "matrix"}], thresholds={"suppressed": 60, "floor": 50})
    path = tmp_path / "plan.yaml"
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    with pytest.raises(TvauditError, match=r"plan.yaml:\d+: `thresholds`: .*`suppressed` \(60\) must be below "
                                           r"`floor` \(50\)"):
        load_plan(path)


def test_a_row_whose_target_errored_entirely_is_written_without_a_regime(tmp_path):
    """neg_s0 lowers gain 0 to 0, where the policy acts NaN: every s0 episode of that row errors. The run still
    writes its outputs; the row has no target cell and no regime, and the warning names the episodes."""
    d = plan_dict(tmp_path, entries=[{"kind": "matrix"}], trials=2)
    d["runtime"]["kwargs"]["nan_when"] = [0, 0.5]
    with pytest.warns(TvauditWarning, match=r"row 'neg_s0' has no counted cell for its target s0 \(every episode "
                                            r"errored: init 0 seed 0: .*non-finite action"):
        summary = Audit(parse_plan(d), tmp_path / "run").run()
    row = next(r for r in summary.rows if r.edit == "neg_s0")
    assert row.target == "s0" and row.target_sr is None and row.regime is None
    assert all(r.regime is not None for r in summary.rows if r.edit != "neg_s0")
    errors = [e for e in summary.errors if e.label == "neg_s0"]
    assert {(e.skill, e.init_index) for e in errors} == {("s0", 0), ("s0", 1)}
    assert "neg_s0,s0,s0," not in (tmp_path / "run" / "cells.csv").read_text()
    report_run(tmp_path / "run")  # the store check accepts it


@pytest.mark.parametrize("name", ["../../../x/victim", "/abs/run", "..", ".", "a\nb", "a/b", ""])
def test_a_plan_name_is_one_safe_path_component(tmp_path, name):
    with pytest.raises(TvauditError, match=r"`name`: .*one path component"):
        parse_plan(plan_dict(tmp_path, name=name, entries=[{"kind": "matrix"}]))


def test_a_study_name_is_one_safe_path_component():
    from tvaudit.audit.study import parse_study

    with pytest.raises(TvauditError, match=r"one path component"):
        parse_study({"name": "../escape"})


@pytest.mark.parametrize("entry, match", [
    ({"kind": "random", "target": "s0", "seeds": [0, 0]}, r"`entries.1.seeds`: .*seed 0 is listed twice"),
    ({"kind": "edit", "label": "two\nlines", "target": "s0", "spec": {"op": "negate", "vectors": ["tau:s0"]}},
     r"`entries.1.label`: .*one line of printable characters"),
])
def test_small_plan_errors(tmp_path, entry, match):
    with pytest.raises(TvauditError, match=match):
        parse_plan(plan_dict(tmp_path, entries=[{"kind": "matrix"}, entry]))


def test_two_entries_with_one_label_name_both_places(tmp_path):
    edit = {"kind": "edit", "label": "x", "target": "s0", "spec": {"op": "negate", "vectors": ["tau:s0"]}}
    d = plan_dict(tmp_path, entries=[{"kind": "matrix"}, edit, {**edit, "spec": {**edit["spec"], "alpha": 0.5}}])
    path = tmp_path / "plan.yaml"
    text = yaml.safe_dump(d, sort_keys=False)
    path.write_text(text)
    lines = [i for i, t in enumerate(text.splitlines(), 1) if "kind: edit" in t]
    with pytest.raises(TvauditError, match=rf"plan.yaml:{lines[1]}: `entries.2`: two different conditions are both "
                                           rf"labelled 'x' \(the other: .*plan.yaml:{lines[0]}: `entries.1`\)"):
        Audit(load_plan(path), tmp_path / "run").run()
    assert not (tmp_path / "run").exists()


def test_missing_checkpoints_name_the_plan_file_and_line(tmp_path):
    edit = {"kind": "edit", "label": "x", "target": "s0",
            "spec": {"op": "negate", "vectors": [str(tmp_path / "nope.safetensors")]}}
    d = plan_dict(tmp_path, entries=[{"kind": "matrix"}, edit])
    path = tmp_path / "plan.yaml"
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    with pytest.raises(TvauditError, match=r"plan.yaml:\d+: `entries.1.spec`: input checkpoint .*nope.safetensors "
                                           r"does not exist"):
        Audit(load_plan(path), tmp_path / "run").run()
    d = plan_dict(tmp_path, entries=[{"kind": "matrix"}])
    d["checkpoints"]["goal"] = str(tmp_path / "gone.safetensors")
    text = yaml.safe_dump(d, sort_keys=False)
    path.write_text(text)
    line = next(i for i, t in enumerate(text.splitlines(), 1) if "gone.safetensors" in t)
    with pytest.raises(TvauditError, match=rf"plan.yaml:{line}: `checkpoints.goal`: checkpoint not found"):
        Audit(load_plan(path), tmp_path / "run").run()
    assert not (tmp_path / "run").exists()
