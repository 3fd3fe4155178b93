"""Adversarial inputs to the audit (issue 11): no result that lies, errors that name file and line,
nothing written or trusted that is refused."""

import os
import stat

import numpy as np
import pytest
import yaml

from audit.test_audit import plan_dict
from audit.test_seeds import plan as bits_plan
from tvaudit.audit.plan import load_plan, parse_plan
from tvaudit.audit.runner import Audit, report_run, stored_plan
from tvaudit.errors import TvauditError
from tvaudit.rollout.lockstep import run_lockstep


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
