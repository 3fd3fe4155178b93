"""`tvaudit audit` with diagnostic entries and `tvaudit diagnose`, end to end on the point-mass
world (tests/diagnostics/world.py), every number against an independent computation."""

import json

import numpy as np
import pytest
from audit.test_audit import expected_count as audit_expected_count
from audit.test_audit import gains_after as audit_gains_after
from audit.test_audit import plan_dict, read_cells
from audit.test_cli import cli
from rollout.pointmass import write_goal
from scipy import stats as sps
from sklearn.metrics import roc_auc_score

from diagnostics.world import DemoBackend
from tvaudit.audit.plan import parse_plan
from tvaudit.audit.runner import Audit
from tvaudit.diagnostics import diagnose
from tvaudit.diagnostics.data import draw_samples
from tvaudit.diagnostics.run import check_before_audit
from tvaudit.errors import TvauditError
from tvaudit.rollout.store import ResultsStore

SEL = range(10)
# tau_k = (own drop, leak on every other gain), chosen so that at alpha 1 the targets end between
# the point mass's success thresholds (s0 2/10, s1 4/10, s2 8/10, s3 0/10) and -tau_s3 stops s2.
TAUS = {"s0": (0.64, 0.1), "s1": (0.58, 0.2), "s2": (0.52, 0.05), "s3": (1.0, 0.55)}
SKILLS = list(TAUS)


def gains_after(edit):
    return audit_gains_after(edit, TAUS)


def expected_count(edit, skill, indices):
    return audit_expected_count(edit, skill, indices, TAUS)


ENTRIES = [
    {"kind": "matrix"},
    {"kind": "sweep", "alphas": [0.5, 1.0]},
    {"kind": "alignment", "layer": "embed", "eps": [0.1, 0.5], "samples": 16},
    {"kind": "calibration", "n_bootstrap": 200, "n_permutations": 100},
    {"kind": "cka", "samples": 16},
    {"kind": "sharpness", "n": 3, "samples": 16},
    {"kind": "interference", "n_permutations": 100},
    {"kind": "action_agreement", "samples": 16},
    {"kind": "energy"},
    {"kind": "path", "pairs": [["s0", "s3"]], "betas": [0, 0.5, 1.0], "samples": 16},
]


def world_plan(tmp_path, entries=ENTRIES, **over):
    import torch
    from safetensors.torch import save_file

    d = plan_dict(tmp_path, entries=entries, **over)
    d["runtime"] = {"factory": "diagnostics.world:build_runtime", "kwargs": {"goal": d["checkpoints"]["goal"]}}
    for k, (s, (own, leak)) in enumerate(TAUS.items()):
        t = torch.full((4,), leak)
        t[k] = own
        save_file({"head.gain": t}, d["checkpoints"]["vectors"][s])
    return d


def write(tmp_path, d):
    import yaml

    path = tmp_path / "plan.yaml"
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    return path


def sr(edit, skill):
    return 10.0 * expected_count(edit, skill, SEL)


@pytest.mark.slow
def test_audit_runs_the_diagnostics_in_the_same_run(tmp_path):
    run = tmp_path / "run"
    cli("audit", write(tmp_path, world_plan(tmp_path)), "--run-dir", run)
    doc = json.loads((run / "diagnostics.json").read_text())
    summary = json.loads((run / "summary.json").read_text())
    assert summary["diagnostics"] == doc
    assert set(doc) == {"schema", "run", "energy", "alignment", "cka", "sharpness", "action_agreement", "paths",
                        "interference", "calibration"}

    # alignment at `embed`: skill k's state moves by eps * |tau_i[k]|, so AS_i = own / leak
    for s, (own, leak) in TAUS.items():
        assert doc["alignment"]["scores"][s] == pytest.approx([own / leak] * 2, rel=1e-5)
    assert doc["alignment"]["data"]["rows"]["s0"] == 16

    # calibration against the stored outcomes, recomputed from the independent closed loop
    cal = doc["calibration"]
    a = np.array([TAUS[s][0] / TAUS[s][1] for s in SKILLS])
    target = np.array([sr({s: 1.0}, s) for s in SKILLS])
    assert list(target) == [20.0, 40.0, 80.0, 0.0]  # the world does what the comment above says
    tests = {t["name"]: t for t in cal["tests"]}
    assert cal["skills"] == SKILLS
    assert tests["spearman_target_sr"]["statistic"] == pytest.approx(sps.spearmanr(a, target).statistic)
    assert tests["auc_suppressed"]["statistic"] == pytest.approx(roc_auc_score((target <= 20).astype(int), a)) == 0.25
    alpha_sup = {s: next((x for x in (0.5, 1.0) if sr({s: x}, s) <= 20), None) for s in SKILLS}
    assert alpha_sup == {"s0": 1.0, "s1": None, "s2": None, "s3": 0.5}
    assert {s: r["alpha_sup"] for s, r in cal["per_skill"].items()} == alpha_sup
    assert tests["kendall_alpha_sup"]["n"] == 2 and tests["kendall_alpha_sup"]["statistic"] is None

    # interference edges from the matrix by hand (b_j - SR_ij >= 50, suppressed rows only)
    edges = {(i, j) for i in SKILLS if sr({i: 1.0}, i) <= 20 for j in SKILLS
             if j != i and sr({}, j) - sr({i: 1.0}, j) >= 50}
    assert edges == {("s3", "s2")}
    assert {(e["source"], e["target"]) for e in doc["interference"]["edges"]} == edges

    # the teacher-forced loss along the path: L1 of gain(beta) * tanh(4 (g - x)) to the expert on the same rows
    samples = draw_samples(DemoBackend(4, 40), "line", SKILLS, 16, 0)
    path = doc["paths"]["pairs"][0]
    for name, edit in (("negation", lambda b: {"s0": b}), ("composition", lambda b: {"s0": -b, "s3": -b})):
        for k, beta in enumerate((0.0, 0.5, 1.0)):
            gains = gains_after(edit(beta) if beta else {})
            for role, skill in (("a", "s0"), ("b", "s3")):
                st = samples[skill].obs["state"].astype(np.float64)
                action = np.float32(gains[SKILLS.index(skill)]) * np.tanh(4 * (st[:, 1] - st[:, 0]))
                loss = np.abs(action - samples[skill].actions[:, 0]).mean()
                assert path[name][f"loss_{role}"][k] == pytest.approx(loss, rel=1e-4, abs=1e-6)
    assert read_cells(run / "paths.csv")[("path_neg_s0@b1", "s3")] == (expected_count({"s0": 1.0}, "s3", SEL), 10)

    # action agreement: alpha 0 is theta_goal (gain 1 = the expert: cosine 1); target SR beside it from the store
    aa = doc["action_agreement"]
    assert aa["alphas"] == [0.0, 0.5, 1.0] and aa["cosine"]["s0"][0] == pytest.approx(1.0)
    assert aa["target_sr"]["s0"] == [sr({}, "s0"), sr({"s0": 0.5}, "s0"), sr({"s0": 1.0}, "s0")]
    assert doc["sharpness"]["by_type"]["expert"]["models"] == 4 and len(doc["sharpness"]["models"]) == 9

    report = (run / "report.md").read_text()
    for title in ("alignment score and its calibration", "CKA by layer", "sharpness", "interference graph",
                  "action agreement", "energy concentration", "Edit paths"):
        assert title in report, title
    for fig in ("diag_alignment_calibration", "diag_cka_layers", "diag_sharpness", "diag_interference",
                "diag_action_agreement", "diag_energy", "paths"):
        assert (run / "figures" / f"{fig}.png").exists(), fig

    # resumable: a second diagnose reads every probe back from the store; --force recomputes the same numbers
    assert set(diagnose(run)["run"]["probes"].values()) == {"stored"}
    with ResultsStore(run / "store.sqlite") as store:  # as if killed after the first probes
        store._db.execute("DELETE FROM meta WHERE key IN ('diagnostic/calibration', 'diagnostic/sharpness')")
        store._db.commit()
    again = diagnose(run)
    assert again["run"]["probes"]["calibration"] == "computed" and again["run"]["probes"]["alignment"] == "stored"
    assert {k: v for k, v in again.items() if k != "run"} == {k: v for k, v in doc.items() if k != "run"}
    (run / "report.md").unlink()
    cli("report", run)
    assert "CKA by layer" in (run / "report.md").read_text()


@pytest.mark.parametrize("entry, message", [
    ({"kind": "alignment", "layer": "vlm.norm"}, r"`entries.1`.*no hidden layer 'vlm.norm'; it exposes embed, out"),
    ({"kind": "cka", "components": ["vlm"]}, r"`entries.1`.*no component 'vlm'; they have all"),
    ({"kind": "path", "pairs": [["s0", "s1"]], "components": ["vlm"]}, r"no component 'vlm'"),
])
def test_a_name_the_policy_does_not_have_fails_before_any_rollout(tmp_path, entry, message):
    plan = parse_plan(world_plan(tmp_path, entries=[{"kind": "matrix"}, entry]))
    with pytest.raises(TvauditError, match=message):
        check_before_audit(plan)
    run = tmp_path / "run"
    out = cli("audit", write(tmp_path, world_plan(tmp_path, entries=[{"kind": "matrix"}, entry])), "--run-dir", run,
              check=False)
    assert out.returncode == 2 and "no " in out.stderr and not run.exists()


@pytest.mark.parametrize("entry, message", [
    ({"kind": "alignment", "eps": [0.1, 0.0]}, r"`entries.1.eps.1`: Input should be greater than 0"),
    ({"kind": "alignment", "eps": []}, r"`entries.1.eps`: List should have at least 1 item"),
    ({"kind": "sharpness", "eps": -0.01}, r"`entries.1.eps`: Input should be greater than 0"),
    ({"kind": "calibration"}, r"needs an `alignment` entry"),
    ({"kind": "interference", "drop": 0}, r"greater than 0"),
])
def test_bad_diagnostic_entries_are_plan_errors(tmp_path, entry, message):
    import tvaudit.diagnostics  # noqa: F401

    with pytest.raises(TvauditError, match=message):
        parse_plan(world_plan(tmp_path, entries=[{"kind": "matrix"}, entry]))


def test_a_policy_without_a_model_is_refused_with_what_to_implement(tmp_path):
    d = world_plan(tmp_path, entries=[{"kind": "matrix"}, {"kind": "energy"}])
    d["runtime"]["factory"] = "diagnostics.world:no_model_runtime"
    with pytest.raises(TvauditError, match=r"GainPolicy has no model\(\); implement .*HiddenStateModel and LossModel"):
        check_before_audit(parse_plan(d))
    # a path entry alone is audited without a model (a served policy's paths): only its loss is left out
    d["entries"] = [{"kind": "path", "pairs": [["s0", "s3"]], "betas": [0, 1.0], "trials": 2}]
    plan = parse_plan(d)
    assert check_before_audit(plan) is False
    run = tmp_path / "run"
    Audit(plan, run).run()
    assert read_cells(run / "paths.csv")[("path_neg_s0@b1", "s3")][1] == 2
    with pytest.raises(TvauditError, match=r"nothing to diagnose .* has no model\(\)"):
        diagnose(run, defaults=False)
    with pytest.raises(TvauditError, match=r"GainPolicy has no model\(\)"):  # the default probes need it too
        diagnose(run)


@pytest.mark.slow
def test_diagnose_refuses_an_unfinished_run_and_another_model(tmp_path):
    run = tmp_path / "run"
    with pytest.raises(TvauditError, match="not a run directory"):
        diagnose(run)
    cli("audit", write(tmp_path, world_plan(tmp_path, entries=[{"kind": "matrix"}])), "--run-dir", run)
    assert not (run / "diagnostics.json").exists()  # the plan asks for none
    out = cli("diagnose", run)  # the defaults: every probe that needs no sweep or path
    doc = json.loads((run / "diagnostics.json").read_text())
    assert {"alignment", "calibration", "cka", "sharpness", "interference", "action_agreement", "energy"} <= set(doc)
    assert "diagnostics.json" in out.stdout
    goal = tmp_path / "goal.safetensors"
    original = goal.read_bytes()
    write_goal(goal, [1.0, 1.0, 1.0, 0.9])  # theta_goal changed since the audit: its diagnostics would lie
    with pytest.raises(TvauditError, match="audited the policy gains:1.000000,1.000000,1.000000,1.000000"):
        diagnose(run)
    goal.write_bytes(original)
    (run / "summary.json").unlink()
    with pytest.raises(TvauditError, match="no summary.json"):
        diagnose(run)
