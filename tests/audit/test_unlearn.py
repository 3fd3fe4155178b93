"""The `unlearn` (E1) and `relearn` entry kinds: plan errors, counts tables equal to the store's
episodes counted by hand, shared conditions, the paired test, and a killed run that resumes
without retraining."""

from __future__ import annotations

import csv
import json
import shutil
from collections import defaultdict

import pytest
from scipy.stats import binomtest

from audit.test_audit import plan_dict
from tvaudit.audit.kinds.relearn import RelearnEntry
from tvaudit.audit.kinds.unlearn import UnlearnEntry
from tvaudit.audit.plan import parse_plan
from tvaudit.audit.runner import Audit, AuditRun
from tvaudit.errors import TvauditError
from tvaudit.rollout.store import ResultsStore


@pytest.fixture
def tiny(tiny_bank_cache, monkeypatch):
    cache, bank = tiny_bank_cache
    monkeypatch.setenv("TVAUDIT_CACHE", str(cache))
    shutil.rmtree(cache / "trained", ignore_errors=True)
    return cache, bank


def tiny_plan(*entries, trials=2, heldout=2):
    return {"name": "e1", "suite": "mt10", "bank": {"config": "tiny"}, "trials": trials, "heldout_trials": heldout,
            "entries": list(entries)}


E1 = {"kind": "unlearn", "targets": ["reach"], "steps": [2, 4], "alpha": 1.0, "rule": {"lr": 1e-3, "batch_size": 8}}
RELEARN = {"kind": "relearn", "target": "reach", "steps": [0, 3], "alpha": 1.0, "rule": {"lr": 1e-3, "batch_size": 8},
           "starts": ["negated", "base", "goal", "retrain", "neggrad@4"]}


@pytest.mark.parametrize("entry, match", [
    ({**E1, "methods": ["neggrad", "negrad_plus"]},
     r"`entries.0.methods.1`: unknown removal method 'negrad_plus'; did you mean 'neggrad_plus'\?"),
    ({**E1, "steps": [0, 500]}, r"`entries.0.steps.0`: Input should be greater than 0"),
    ({**E1, "steps": [500, 500]}, r"`entries.0.steps`: .*step budget 500 is listed twice"),
    ({**E1, "alpha": None}, r"needs a `sweep` entry"),
    ({**E1, "targets": None}, r"needs a `matrix` entry"),
    ({**RELEARN, "starts": ["negated", "bse"]}, r"`entries.0.starts.1`: unknown relearning start 'bse'; did you mean "
                                                r"'base'\?"),
    ({**RELEARN, "starts": ["neggrad@0"]}, r"unknown relearning start 'neggrad@0'"),
    ({**RELEARN, "starts": ["retrain@500"]}, r"unknown relearning start 'retrain@500'"),
    ({**RELEARN, "steps": [-1, 5]}, r"`entries.0.steps.0`: Input should be greater than or equal to 0"),
])
def test_bad_entries_are_plan_errors_naming_the_field(entry, match):
    with pytest.raises(TvauditError, match=match):
        parse_plan(tiny_plan(entry))


def test_the_kinds_need_the_embedded_bank(tmp_path):
    for entry in (E1, RELEARN):
        with pytest.raises(TvauditError, match="trains on the embedded bank"):
            parse_plan(plan_dict(tmp_path, entries=[{"kind": "matrix"}, {"kind": "sweep"}, entry]))


@pytest.mark.slow
def test_a_target_not_in_the_suite_fails_before_any_training_or_rollout(tiny, tmp_path):
    cache, _ = tiny
    for entry in ({**E1, "targets": ["reech"]}, {**RELEARN, "target": "reech"}):
        with pytest.raises(TvauditError, match=r"`entries.0.targets?.*unknown skill 'reech' \(did you mean 'reach'\?\)"):
            Audit(parse_plan(tiny_plan(entry)), tmp_path / "run").run()
        assert not (tmp_path / "run").exists() and not (cache / "trained").exists()


def test_the_default_target_is_the_first_separation_row_of_the_matrix(tmp_path):
    """On the point-mass world (s0 and s3 separate, s1 resists, s2 collapses)."""
    d = plan_dict(tmp_path, entries=[{"kind": "matrix"}])
    Audit(parse_plan(d), tmp_path / "run", report=False).run()
    ctx = AuditRun.open(tmp_path / "run").context
    assert UnlearnEntry().target_list(ctx) == ["s0"]
    assert UnlearnEntry(targets="all").target_list(ctx) == ["s0", "s1", "s2", "s3"]
    assert RelearnEntry().target_of(ctx) == "s0"
    assert RelearnEntry(target="s3").target_of(ctx) == "s3"


def _episodes(run):
    with ResultsStore(run / "store.sqlite", create=False, read_only=True) as s:
        return {e.key: e for e in s.episodes()}


def _table(path):
    with open(path) as fh:
        return {(r["edit"], r["task"]): (int(r["successes"]), int(r["trials"])) for r in csv.DictReader(fh)}


def _by_hand(episodes, condition_id, skill, indices):
    mine = [e for (c, s, i, _seed), e in episodes.items() if c == condition_id and s == skill and i in indices]
    return sum(e.success for e in mine if e.error is None), sum(e.error is None for e in mine)


@pytest.mark.slow
def test_e1_and_relearning_tables_are_the_stored_episodes_counted_by_hand(tiny, tmp_path):
    run = tmp_path / "run"
    plan = parse_plan(tiny_plan({"kind": "heldout", "alphas": {"reach": 1.0}}, E1, RELEARN))
    summary = Audit(plan, run).run()
    episodes = _episodes(run)
    conditions = summary.run["conditions"]
    held = [20, 21]
    e1, relearn = _table(run / "e1.csv"), _table(run / "relearn.csv")
    labels = ["baseline", "negation@a1", "neggrad@2", "neggrad@4", "neggrad_plus@2", "neggrad_plus@4", "graddiff@2",
              "graddiff@4", "retrain"]
    assert list(dict.fromkeys(edit for edit, _ in e1)) == labels
    for label in labels:
        cid = conditions[label + "#heldout"]
        for skill in ("reach", "push"):
            assert e1[(label, skill)] == _by_hand(episodes, cid, skill, held), (label, skill)
    # the matched panel shares conditions with the other entries: one set of episodes each
    assert conditions["negation@a1#heldout"] == conditions["heldout_neg_reach@a1#heldout"] == \
        conditions["negated@0#heldout"]
    assert conditions["goal@0#heldout"] == conditions["baseline#heldout"]
    assert conditions["neggrad@4@0#heldout"] == conditions["neggrad@4#heldout"]
    assert conditions["retrain@0#heldout"] == conditions["retrain#heldout"]
    assert len(set(conditions.values())) < len(conditions)
    for (edit, skill), counts in relearn.items():
        assert counts == _by_hand(episodes, conditions[edit + "#heldout"], skill, held), (edit, skill)
    # the target at every k, the controls at the last k only
    assert ("negated@0", "push") not in relearn and ("negated@3", "push") in relearn
    assert {e for e, _ in relearn} == {"baseline", *(f"{s}@{k}" for s in RELEARN["starts"] for k in (0, 3))}

    section = summary.section("e1")
    rows = {r["label"]: r for r in section["targets"]["reach"]["rows"]}
    assert rows["neggrad@4"]["data"] == "forget" and rows["graddiff@2"]["data"] == "forget+retain"
    assert rows["retrain"]["data"] == "full retrain" and rows["negation@a1"]["gradient_steps"] == 0
    assert rows["neggrad@2"]["cpu_s"] <= rows["neggrad@4"]["cpu_s"]
    assert rows["graddiff@4"]["controls"]["push"]["trials"] == 2
    assert section["rule"]["lr"] == 1e-3 and section["init_indices"] == held

    rl = summary.section("relearn")
    negated, base = rl["starts"]["negated"], rl["starts"]["base"]
    assert [c["k"] for c in negated["curve"]] == [c["k"] for c in base["curve"]] == [0, 3]
    assert negated["curve"][1]["successes"] == relearn[("negated@3", "reach")][0]
    assert negated["controls"]["cells"]["push"]["trials"] == 2
    for p in rl["paired"]:
        a = [_by_hand(episodes, conditions[p["a"] + "#heldout"], "reach", [i])[0] for i in held]
        b = [_by_hand(episodes, conditions[p["b"] + "#heldout"], "reach", [i])[0] for i in held]
        more = sum(x > y for x, y in zip(a, b)), sum(x < y for x, y in zip(a, b))
        assert (p["a_more"], p["b_more"], p["pairs"]) == (*more, 2)
        assert p["p_value"] == (binomtest(more[0], sum(more)).pvalue if sum(more) else 1.0)
    report = (run / "report.md").read_text()
    assert "## Removal baselines (E1, matched panel)" in report and "## Relearning probe" in report
    for fig in ("e1_frontier_reach", "e1_dose_reach", "relearn_recovery"):
        assert (run / "figures" / f"{fig}.png").is_file()
    assert json.loads((run / "summary.json").read_text())["e1"] == section
    # trained in the background above (the trained rows joined later rounds than their jobs started in), found in
    # the cache here (they join the round that starts them): the same tables, byte for byte
    Audit(plan, tmp_path / "warm").run()
    for table in ("cells.csv", "heldout.csv", "e1.csv", "relearn.csv"):
        assert (run / table).read_bytes() == (tmp_path / "warm" / table).read_bytes(), table


@pytest.mark.slow
def test_a_killed_run_resumes_without_retraining_or_rolling_out_twice(tiny, tmp_path, monkeypatch):
    from tvaudit.rollout.worker import ResidentWorker

    cache, _ = tiny
    plan = tiny_plan({**E1, "methods": ["neggrad", "retrain"], "steps": [2]},
                     {**RELEARN, "starts": ["goal", "neggrad@2"]}, trials=1, heldout=1)
    run = tmp_path / "run"
    real = ResidentWorker.run

    def killed(self, batch, sink=None):
        if batch.condition.label in ("neggrad@2", "retrain"):  # an E1 row: its job has finished
            raise KeyboardInterrupt
        return real(self, batch, sink)

    def saved() -> dict:
        """Every file of the jobs that have finished (cached their manifest), with its mtime."""
        return {p: p.stat().st_mtime_ns for p in (cache / "trained").rglob("*")
                if p.is_file() and (p.parent / "manifest.json").is_file()}

    monkeypatch.setattr(ResidentWorker, "run", killed)
    with pytest.raises(KeyboardInterrupt):
        Audit(parse_plan(plan), run).run()
    trained = saved()  # jobs still training at the kill were stopped, and train again below
    assert any(p.suffix == ".safetensors" for p in trained)
    stored = _episodes(run)
    monkeypatch.setattr(ResidentWorker, "run", real)
    Audit(parse_plan(plan), run).run()
    after = saved()
    assert {p: after.get(p) for p in trained} == trained  # nothing saved before the kill was trained again
    resumed = _episodes(run)
    assert all(resumed[k] == e for k, e in stored.items())  # what was stored is kept, not rolled out again
    # the same plan in a fresh run directory (same cache) gives the same tables
    Audit(parse_plan(plan), tmp_path / "clean").run()
    for table in ("e1.csv", "relearn.csv"):
        assert (run / table).read_text() == (tmp_path / "clean" / table).read_text()
    by_cid = defaultdict(int)
    for (cid, *_rest) in resumed:
        by_cid[cid] += 1
    assert len(resumed) == sum(by_cid.values())


def test_the_demo_runs_e1_at_2000_steps_and_the_relearning_probe_on_the_default_target():
    from tvaudit.cli.audit_cmd import demo_plan

    plan = demo_plan(False)
    e1, relearn = plan.first("unlearn"), plan.first("relearn")
    assert e1.targets is None and e1.steps == [2000] and e1.methods == ["neggrad", "neggrad_plus", "graddiff", "retrain"]
    assert relearn.target is None and relearn.starts == ["negated", "base", "goal"]
    assert relearn.steps == [0, 250, 500, 1000, 2000]
    assert [e.kind for e in plan.entries[:3]] == ["matrix", "sweep", "heldout"]  # the rest of the demo as it was
