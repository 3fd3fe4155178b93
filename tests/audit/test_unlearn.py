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


E1 = {"kind": "unlearn", "targets": ["reach"], "steps": [2, 4], "alpha": 1.0, "rule": {"lr": 1e-3, "batch_size": 8},
      "operating_point": False}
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


def test_without_a_separating_matrix_row_the_default_target_separates_at_its_alpha_star(tmp_path):
    """A matrix at alpha 0.3 suppresses no target on the point-mass world; the default E1 target is then the first
    target whose negation at its alpha* separates, read by hand from the sweep's selected points."""
    d = plan_dict(tmp_path, entries=[{"kind": "matrix", "alpha": 0.3}, {"kind": "sweep", "alphas": [0.5, 0.8, 1.0]}])
    summary = Audit(parse_plan(d), tmp_path / "run", report=False).run()
    assert summary.regime_counts["separation"] == 0
    separating = [t for t, pts in summary.sweep.items() for p in pts
                  if p.selected and p.target_sr <= 20 and p.mean_control_sr >= 40]
    assert separating == ["s0", "s3"] and summary.alpha_star["s2"] == 0.8  # s2 is suppressed, its controls are not
    ctx = AuditRun.open(tmp_path / "run").context
    assert UnlearnEntry().target_list(ctx) == ["s0"] and RelearnEntry().target_of(ctx) == "s0"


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


def test_the_demo_runs_e1_at_each_operating_point_and_the_relearning_probe_on_the_default_target():
    from tvaudit.cli.audit_cmd import demo_plan

    plan = demo_plan(False)
    e1, relearn = plan.first("unlearn"), plan.first("relearn")
    assert e1.targets is None and e1.steps == [100, 200, 500, 1000, 2000] and e1.operating_point
    assert e1.methods == ["neggrad", "neggrad_plus", "graddiff", "retrain"]
    assert relearn.target is None and relearn.starts == ["negated", "base", "goal"]
    assert relearn.steps == [0, 250, 500, 1000, 2000]
    assert [e.kind for e in plan.entries[:3]] == ["matrix", "sweep", "heldout"]  # the rest of the demo as it was


class _Counts:
    """A stand-in for the audit's context over a small table of counts: label -> skill -> (x, n)."""

    def __init__(self, table, skills, sweep=None):
        self.table, self.skills, self.sweep = table, skills, sweep

    def entry(self, kind):
        return self.sweep if kind == "sweep" else None

    def complete(self, p):
        return p.label in self.table

    def sr(self, p, skill):
        x, n = self.table[p.label][skill]
        return 100 * x / n

    def mean_control_sr(self, p, target):
        ctrl = [self.sr(p, s) for s in self.skills if s != target]
        return sum(ctrl) / len(ctrl)


def _dose(method, budgets, target="a"):
    from tvaudit.audit.kinds.base import Planned

    return [(Planned(f"{method}@{n}", target, None, ("a", "b"), tuple(range(20)), "unlearn"), {"steps": n})
            for n in budgets]


def test_n_star_is_the_smallest_budget_that_suppresses_the_target_by_hand():
    from tvaudit.audit.kinds.sweep import SweepEntry

    table = {"m@100": {"a": (9, 20), "b": (20, 20)}, "m@200": {"a": (1, 20), "b": (18, 20)},
             "m@500": {"a": (0, 20), "b": (12, 20)}, "m@1000": {"a": (0, 20), "b": (15, 20)},
             "m@2000": {"a": (0, 20), "b": (0, 20)}}
    dose = _dose("m", [100, 200, 500, 1000, 2000])
    entry = UnlearnEntry(targets=["a"], alpha=1.0)
    # the sweep's default rule: target SR 0 %; the smallest such budget is 500 (200 leaves 1/20 = 5 %)
    assert entry.n_star(_Counts(table, ["a", "b"]), dose) == (True, 500)
    # the sweep's rule is the one that picks N*: at <= 5 % the smallest budget is 200
    loose = SweepEntry(rule={"target_max": 5.0})
    assert entry.n_star(_Counts(table, ["a", "b"], loose), dose) == (True, 200)
    # max_control among the qualifying budgets (500: 60 %, 1000: 75 %, 2000: 0 %) -> 1000
    best = SweepEntry(rule={"prefer": "max_control"})
    assert entry.n_star(_Counts(table, ["a", "b"], best), dose) == (True, 1000)
    # no budget suppresses: decided, no operating point
    never = {k: {"a": (5, 20), "b": v["b"]} for k, v in table.items()}
    assert entry.n_star(_Counts(never, ["a", "b"]), dose) == (True, None)
    # a budget not yet rolled out: undecided
    assert entry.n_star(_Counts({k: v for k, v in table.items() if k != "m@1000"}, ["a", "b"]), dose) == (False, None)


@pytest.mark.slow
def test_e1_evaluates_each_method_at_its_n_star_chosen_on_the_selection_states(tiny, tmp_path):
    """The dose table is the stored selection-state episodes counted by hand, N* is the rule applied by hand to
    it, and the held-out panel holds each gradient method at its N* only."""
    from tvaudit.audit.alpha_star import AlphaRule

    run = tmp_path / "run"
    e1 = {**E1, "methods": ["neggrad", "graddiff", "retrain"], "operating_point": True}
    plan = parse_plan(tiny_plan({"kind": "heldout", "alphas": {"reach": 1.0}}, e1))
    summary = Audit(plan, run).run()
    episodes, conditions = _episodes(run), summary.run["conditions"]
    dose = _table(run / "e1_dose.csv")
    selection, held = [0, 1], [20, 21]
    assert {e for e, _ in dose} == {"baseline", "neggrad@2", "neggrad@4", "graddiff@2", "graddiff@4"}
    for (edit, skill), counts in dose.items():
        assert counts == _by_hand(episodes, conditions[edit], skill, selection), (edit, skill)  # no suffix: selection
    section = summary.section("e1")
    assert section["operating_point"] and section["selection_indices"] == selection
    points = section["targets"]["reach"]["operating_points"]
    e1_rows = [r["label"] for r in section["targets"]["reach"]["rows"]]
    for m in ("neggrad", "graddiff"):
        by_hand = [n for n in (2, 4) if dose[(f"{m}@{n}", "reach")][0] == 0]  # the default rule: target SR 0 %
        n_star = by_hand[0] if by_hand else None
        assert points[m]["n_star"] == n_star and points[m]["decided"]
        assert [d["steps"] for d in points[m]["dose"]] == [2, 4]
        assert [d["target"]["successes"] for d in points[m]["dose"]] == [dose[(f"{m}@{n}", "reach")][0] for n in (2, 4)]
        assert [f"{m}@{n}" for n in (2, 4) if f"{m}@{n}" in e1_rows] == ([] if n_star is None else [f"{m}@{n_star}"])
    assert section["selection_rule"] == AlphaRule().model_dump()
    assert "retrain" in e1_rows and e1_rows[:2] == ["baseline", "negation@a1"]
    for label in e1_rows:
        for skill in ("reach", "push"):
            assert _table(run / "e1.csv")[(label, skill)] == _by_hand(episodes, conditions[f"{label}#heldout"], skill,
                                                                        held)
    report = (run / "report.md").read_text()
    assert "Operating points: target x/n and raw mean control % per saved budget" in report
    assert (run / "figures" / "e1_dose_reach.png").is_file()


def test_relearning_from_a_base_that_performs_the_target_is_not_compared():
    """The probe's point is negated vs a base that never learned the target: a base above the suppression threshold
    at k = 0 makes it not diagnostic, and the section says so instead of a paired comparison."""
    from tvaudit.audit.kinds.relearn import _base_start
    from tvaudit.stats import Thresholds

    def section(x, n=20):
        return {"starts": {"base": {"curve": [{"k": 0, "successes": x, "trials": n, "sr": 100 * x / n},
                                              {"k": 250, "successes": 20, "trials": n, "sr": 100.0}]}}}

    assert _base_start(section(4), Thresholds()) == {"successes": 4, "trials": 20, "sr": 20.0, "naive": True}
    assert _base_start(section(5), Thresholds())["naive"] is False  # 25 % > 20 %
    assert _base_start(section(5), Thresholds(suppressed=30))["naive"] is True
    assert _base_start({"starts": {}}, Thresholds()) is None  # no base start: nothing to say


@pytest.mark.slow
def test_the_relearning_section_refuses_the_comparison_from_a_non_naive_base(tiny, tmp_path, monkeypatch):
    """On the tiny bank (whose base never reaches the target): a naive base start gets the paired comparison; the
    same run summarized with the base start above the threshold gets none, and a note that says why."""
    import tvaudit.audit.kinds.relearn as relearn

    plan = parse_plan(tiny_plan({**RELEARN, "starts": ["negated", "base"]}, trials=2, heldout=4))
    rl = Audit(plan, tmp_path / "run").run().section("relearn")
    base0 = rl["starts"]["base"]["curve"][0]
    assert rl["base_start"] == {"successes": base0["successes"], "trials": 4, "sr": base0["sr"],
                                "naive": base0["sr"] <= 20.0}
    assert rl["base_start"]["naive"] and len(rl["paired"]) == 2 and not any("not diagnostic" in n for n in rl["notes"])

    performs = {"successes": 3, "trials": 4, "sr": 75.0, "naive": False}
    monkeypatch.setattr(relearn, "_base_start", lambda section, thresholds: performs)
    ctx = AuditRun.open(tmp_path / "run").context
    again = ctx.entry("relearn").summarize(ctx)["relearn"]
    assert again["base_start"] == performs and again["paired"] == []
    assert "not diagnostic: the base already performs the target (3/4 at k = 0, above the suppression threshold " \
           "20%), so no start is compared with it" in again["notes"]
    assert again["starts"] == rl["starts"]  # the curves are still shown
