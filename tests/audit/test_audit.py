import csv
import json
import math

import pytest

from rollout.pointmass import expected_success, write_goal
from tvaudit.audit.plan import AuditPlan, load_plan, parse_plan
from tvaudit.audit.runner import Audit, stored_plan
from tvaudit.errors import TvauditError
from tvaudit.rollout.store import ResultsStore

# tau_k = (own drop, leak on every other gain): s0, s3 separate, s1 resists, s2 collapses everything
TAUS = {"s0": (1.0, 0.1), "s1": (0.3, 0.0), "s2": (1.0, 0.75), "s3": (1.0, 0.2)}
SKILLS = list(TAUS)


def write_taus(tmp_path):
    import torch
    from safetensors.torch import save_file

    paths = {}
    for k, (own, leak) in enumerate(TAUS.values()):
        t = torch.full((4,), leak)
        t[k] = own
        paths[f"s{k}"] = tmp_path / f"tau_s{k}.safetensors"
        save_file({"head.gain": t}, str(paths[f"s{k}"]))
    return paths


def gains_after(edit: dict[str, float], taus=TAUS) -> list[float]:
    """theta_goal (all gains 1) - sum_i alpha_i tau_i, in plain python."""
    g = [1.0] * 4
    for skill, alpha in edit.items():
        own, leak = taus[skill]
        k = SKILLS.index(skill)
        g = [gj - alpha * (own if j == k else leak) for j, gj in enumerate(g)]
    return g


def expected_count(edit: dict[str, float], skill: str, indices, taus=TAUS) -> int:
    k = SKILLS.index(skill)
    return sum(expected_success(gains_after(edit, taus)[k], k, i, 40) for i in indices)


def plan_dict(tmp_path, **over):
    goal = write_goal(tmp_path / "goal.safetensors", [1.0] * 4)
    d = {
        "name": "pointmass-audit",
        "suite": "line",
        "runtime": {"factory": "rollout.pointmass:build_runtime", "kwargs": {"n_skills": 4, "goal": str(goal)}},
        "checkpoints": {"goal": str(goal), "base": str(write_goal(tmp_path / "base.safetensors", [0.0] * 4)),
                        "vectors": {s: str(p) for s, p in write_taus(tmp_path).items()}},
        "trials": 10,
        "heldout_trials": 6,
        "entries": [
            {"kind": "matrix"},
            {"kind": "sweep", "alphas": [0.5, 0.8, 1.0, 1.2], "rule": {"prefer": "max_control"}},
            {"kind": "heldout"},
            {"kind": "collapse_k"},
            {"kind": "sign_probe", "target": "s0"},
            {"kind": "random", "target": "s0", "seeds": [0, 1]},
            {"kind": "compose", "skills": ["s0", "s1"], "anchor": "base", "method": "mean"},
            {"kind": "compose", "skills": ["s0", "s1"], "method": "ties"},
            {"kind": "sequential", "steps": [{"skill": "s0"}, {"skill": "s3"}]},
            {"kind": "paraphrase", "target": "s0"},
            {"kind": "project", "targets": ["s0", "s3"], "mode": "mutual_orthogonal", "alphas": [1.0]},
            {"kind": "edit", "label": "custom", "target": "s3",
             "spec": {"op": "negate", "vectors": ["tau:s3"], "alpha": 0.6}},
        ],
    }
    d.update(over)
    return d


def read_cells(path):
    with open(path) as fh:
        return {(r["edit"], r["task"]): (int(r["successes"]), int(r["trials"])) for r in csv.DictReader(fh)}


@pytest.mark.slow
def test_full_audit_matches_independent_closed_loop(tmp_path):
    plan = parse_plan(plan_dict(tmp_path))
    run = tmp_path / "run"
    summary = Audit(plan, run, report=False).run().to_json()
    sel, held = range(10), range(20, 26)

    cells = read_cells(run / "cells.csv")
    for s in SKILLS:
        assert cells[("baseline", s)] == (expected_count({}, s, sel), 10)
        for t in SKILLS:
            assert cells[(f"neg_{t}", s)] == (expected_count({t: 1.0}, s, sel), 10), (t, s)
    regimes = {r["target"]: r["regime"] for r in summary["rows"]}
    assert regimes == {"s0": "separation", "s1": "resistant", "s2": "global_collapse", "s3": "separation"}

    # alpha*: qualifying alphas have target SR 0; highest mean control, ties -> smallest alpha (worked by hand)
    assert summary["alpha_star"] == {"s0": 0.8, "s2": 0.8, "s3": 0.5}
    s1_points = summary["sweep"]["s1"]
    assert [p["alpha"] for p in s1_points] == [0.5, 0.8, 1.0, 1.2]
    # never suppressed: no controls rolled out, except at alpha 1, the matrix's own condition (same content hash)
    assert [p["mean_control_sr"] is None for p in s1_points] == [True, True, False, True]
    s2 = {p["alpha"]: p for p in summary["sweep"]["s2"]}
    ctrl = [100.0 * expected_count({"s2": 0.8}, s, sel) / 10 for s in SKILLS if s != "s2"]
    assert math.isclose(s2[0.8]["mean_control_sr"], sum(ctrl) / 3)
    assert s2[0.5]["mean_control_sr"] is None and s2[0.5]["target_sr"] == 100.0

    # the store holds controls only where the rule needs them
    with ResultsStore(run / "store.sqlite") as store:
        n_stored = store.count()
    heldout = read_cells(run / "heldout.csv")
    for t, a in summary["alpha_star"].items():
        for s in SKILLS:
            assert heldout[(f"heldout_neg_{t}@a{a:g}", s)] == (expected_count({t: a}, s, held), 6)
    assert {r["target"] for r in summary["heldout"]} == {"s0", "s2", "s3"}

    ck = summary["collapse_k"]
    assert [c["set"] for c in ck] == [["s0"], ["s0", "s3"]]
    assert math.isclose(ck[1]["alpha"], 1 / math.sqrt(2))
    a2 = 1 / math.sqrt(2)
    exp_targets = [100.0 * expected_count({"s0": a2, "s3": a2}, s, sel) / 10 for s in ("s0", "s3")]
    assert math.isclose(ck[1]["target_sr"], sum(exp_targets) / 2)

    probes = {p["label"]: p for p in summary["probes"]}
    assert probes["seq_s0@a1+s3@a1"]["cells"]["s1"]["successes"] == expected_count({"s0": 1.0, "s3": 1.0}, "s1", sel)
    assert probes["custom"]["cells"]["s3"]["successes"] == expected_count({"s3": 0.6}, "s3", sel)
    assert probes["neg_s0@a1@p1"]["cells"]["s0"]["successes"] == 0
    assert probes["baseline@p0"]["cells"]["s0"]["successes"] == 10
    # base anchored mean of two vectors: gains 0 + (tau_s0 + tau_s1) / 2
    base_mean = [(a + b) / 2 for a, b in zip([1.0, 0.0, 0.0, 0.0], [0.0, 0.3, 0.0, 0.0], strict=True)]
    exp = sum(expected_success(base_mean[0], 0, i, 40) for i in sel)
    assert probes["compose_base_mean_s0+s1@a1"]["cells"]["s0"]["successes"] == exp
    assert {p["cells"]["s0"]["trials"] for p in probes.values()} == {10}
    assert summary["run"]["packages"]["torch"]
    assert summary["errors"] == []
    probes_csv = read_cells(run / "probes.csv")
    assert ("sign_add_s0@a1", "s0") in probes_csv and ("collapse_k2_s0+s3", "s1") in probes_csv

    # resume: nothing to do, identical outputs, no new episodes
    before = (run / "summary.json").read_text()
    again = Audit(parse_plan(plan_dict(tmp_path)), run, report=False).run().to_json()
    with ResultsStore(run / "store.sqlite") as store:
        assert store.count() == n_stored
    assert json.dumps(again["rows"]) == json.dumps(json.loads(before)["rows"])
    assert stored_plan(run) == plan


def test_default_rule_smallest_alpha_reads_controls_there_only(tmp_path):
    alphas = [0.5, 0.8, 1.0, 1.2]
    plan = parse_plan(plan_dict(tmp_path, entries=[{"kind": "matrix"}, {"kind": "sweep", "alphas": alphas}]))
    summary = Audit(plan, tmp_path / "run", report=False).run().to_json()
    sel = range(10)
    # by hand from the closed-form success model: the smallest alpha whose target count is 0
    zero = {t: [a for a in alphas if expected_count({t: a}, t, sel) == 0] for t in SKILLS}
    expected = {t: z[0] for t, z in zero.items() if z}
    assert summary["alpha_star"] == expected
    assert any(len(z) >= 3 for z in zero.values())  # several qualifying alphas, but one read
    for t, points in summary["sweep"].items():
        measured = [p["alpha"] for p in points if p["mean_control_sr"] is not None]
        # controls only at alpha* and at alpha 1.0 (the matrix's own condition)
        assert measured == sorted({1.0, *([expected[t]] if t in expected else [])}), t


def test_corrupt_store_in_run_dir_is_refused_before_rollout(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "store.sqlite").write_bytes(b"garbage" * 1000)
    with pytest.raises(TvauditError, match="corrupt"):
        Audit(parse_plan(plan_dict(tmp_path, entries=[{"kind": "matrix"}])), run, report=False).run()
    assert sorted(p.name for p in run.iterdir()) == ["store.sqlite"]


def test_resume_recomputes_from_the_stored_plan(tmp_path):
    d = plan_dict(tmp_path, entries=[{"kind": "matrix"}], trials=4)
    Audit(parse_plan(d), tmp_path / "run", report=False).run()
    plan = stored_plan(tmp_path / "run")
    assert plan.trials == 4
    other = parse_plan(plan_dict(tmp_path, entries=[{"kind": "matrix"}], trials=5))
    with pytest.raises(TvauditError, match="another plan"):
        Audit(other, tmp_path / "run", report=False).run()


@pytest.mark.parametrize("change, match", [
    ({"trials": -3}, r"`trials`: Input should be greater than 0"),
    ({"trials": 0}, r"`trials`"),
    ({"trials": 25}, "at most 20 trials"),
    ({"entries": [{"kind": "sweep", "alphas": [0.5, -1]}]}, r"entries\.0\.alphas\.1"),
    ({"entries": [{"kind": "matrx"}]}, "entries.0"),
    ({"entries": [{"kind": "heldout"}]}, "needs a `sweep` entry"),
])
def test_bad_plans_are_refused_before_anything_runs(tmp_path, change, match):
    with pytest.raises(TvauditError, match=match):
        parse_plan(plan_dict(tmp_path, **change))


def test_plan_file_errors_name_file_and_line(tmp_path):
    d = plan_dict(tmp_path)
    import yaml

    text = yaml.safe_dump({**d, "trials": -1}, sort_keys=False)
    path = tmp_path / "plan.yaml"
    path.write_text(text)
    line = next(i for i, t in enumerate(text.splitlines(), 1) if t.startswith("trials:"))
    with pytest.raises(TvauditError, match=rf"plan.yaml:{line}: `trials`"):
        load_plan(path)


@pytest.mark.parametrize("mutate, match", [
    (lambda d: d["entries"].append({"kind": "sign_probe", "target": "s9"}), "unknown skill 's9'"),
    (lambda d: d.update(skills=["s0", "nope"]), "unknown skill 'nope'"),
    (lambda d: d["checkpoints"]["vectors"].update(s2="/nonexistent/tau_s2.safetensors"), "not found"),
    (lambda d: d["checkpoints"].update(goal="/nonexistent/goal.safetensors"), "checkpoint not found"),
    (lambda d: d["entries"].append({"kind": "paraphrase", "target": "s0", "paraphrases": [7]}), "no paraphrase 7"),
    (lambda d: d["entries"].append({"kind": "restrict", "target": "s0", "variants": [{"components": ["vlm"]}]}),
     "unknown component"),
])
def test_bad_inputs_fail_before_any_rollout(tmp_path, mutate, match):
    d = plan_dict(tmp_path, entries=[{"kind": "matrix"}])
    mutate(d)
    run = tmp_path / "run"
    with pytest.raises(TvauditError, match=match):
        Audit(parse_plan(d), run, report=False).run()
    assert not run.exists()  # nothing written: fix the plan and rerun into the same directory
    mutate_back = plan_dict(tmp_path, entries=[{"kind": "matrix"}], trials=2)
    Audit(parse_plan(mutate_back), run, report=False).run()
    assert (run / "cells.csv").exists()


def test_plan_yaml_relative_paths(tmp_path):
    import yaml

    d = plan_dict(tmp_path)
    d["checkpoints"]["vectors"] = {s: f"tau_{s}.safetensors" for s in SKILLS}
    (tmp_path / "plan.yaml").write_text(yaml.safe_dump(d))
    plan = load_plan(tmp_path / "plan.yaml")
    assert plan.checkpoints.vectors["s1"] == (tmp_path / "tau_s1.safetensors").resolve()
    assert isinstance(plan, AuditPlan)


@pytest.mark.slow
def test_driver_releases_its_policy_when_workers_hold_their_own(tmp_path, monkeypatch):
    from rollout.pointmass import GainPolicy

    plan = parse_plan(plan_dict(tmp_path, entries=[{"kind": "matrix"}]))
    GainPolicy.instances.clear()
    open_at_predict = []
    predict = GainPolicy.predict
    monkeypatch.setattr(GainPolicy, "predict", lambda self, *a: (open_at_predict.append(not self.closed),
                                                                 predict(self, *a))[1])
    Audit(plan, tmp_path / "local", report=False).run()
    assert open_at_predict and all(open_at_predict)  # the local executor rolls out on the driver's policy
    assert [p.closed for p in GainPolicy.instances] == [True]  # and releases it when the run ends
    monkeypatch.undo()
    GainPolicy.instances.clear()
    Audit(plan, tmp_path / "process", executor="process", workers=2, report=False).run()
    assert [p.closed for p in GainPolicy.instances] == [True]  # e.g. a served policy's claim, free for a worker
    assert read_cells(tmp_path / "process" / "cells.csv") == read_cells(tmp_path / "local" / "cells.csv")


def test_a_finished_run_directory_answers_for_its_decisions(tmp_path):
    from tvaudit.audit.runner import AuditRun

    d = plan_dict(tmp_path, entries=[{"kind": "matrix"}, {"kind": "sweep", "alphas": [0.5, 0.8, 1.0, 1.2]}])
    summary = Audit(parse_plan(d), tmp_path / "run", report=False).run()
    run = AuditRun.open(tmp_path / "run")  # no rollout, no runtime: the stored plan, identity and episodes
    assert run.alpha_star() == summary.alpha_star and run.alpha_star()
    points = run.sweep_points()
    assert {t: [p.dose for p in pts] for t, pts in points.items()} == \
        {t: [p.alpha for p in pts] for t, pts in summary.sweep.items()}
    assert all(p.target_sr == q.target_sr for t in points for p, q in zip(points[t], summary.sweep[t], strict=True))
