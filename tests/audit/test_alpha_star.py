from rollout.pointmass import write_goal
from tvaudit.audit.alpha_star import AlphaRule, DosePoint, select_dose
from tvaudit.audit.plan import parse_plan
from tvaudit.audit.runner import Audit

from audit.test_audit import plan_dict


def test_paper_t0_grid():
    # Supp. B measured grid for t0 (target, mean control): 0.7 and 0.8 tie at 75 -> the smaller alpha
    pts = [DosePoint(0.5, 60, 83), DosePoint(0.6, 10, 77), DosePoint(0.7, 0, 75), DosePoint(0.8, 0, 75),
           DosePoint(1.0, 0, 38), DosePoint(1.1, 0, 33), DosePoint(1.5, 0, 0)]
    assert select_dose(pts) == 0.7
    assert select_dose(pts, AlphaRule(prefer="smallest")) == 0.7
    assert select_dose(pts, AlphaRule(target_max=10)) == 0.6  # 0.6 qualifies at <= 10 and has the best controls


def test_max_control_beats_smallest_when_they_differ():
    pts = [DosePoint(1.0, 0, 40), DosePoint(1.25, 0, 60), DosePoint(1.5, 0, 0)]
    assert select_dose(pts) == 1.0  # the default: the smallest alpha with target SR 0
    assert select_dose(pts, AlphaRule(prefer="max_control")) == 1.25
    assert AlphaRule().needs_controls(pts) == pts[:1]
    assert AlphaRule(prefer="max_control").needs_controls(pts) == pts


def test_no_qualifying_alpha_and_unmeasured_controls():
    assert select_dose([DosePoint(0.5, 5, 90), DosePoint(1.0, 100, None)]) is None
    # controls not rolled out anywhere: the smallest qualifying alpha
    assert select_dose([DosePoint(1.5, 0, None), DosePoint(1.0, 0, None)]) == 1.0
    # max_control: a measured point beats unmeasured ones
    assert select_dose([DosePoint(1.0, 0, None), DosePoint(1.5, 0, 10)], AlphaRule(prefer="max_control")) == 1.5


def test_non_diagnostic_target_gets_no_alpha_star(tmp_path):
    d = plan_dict(tmp_path, entries=[{"kind": "matrix"}, {"kind": "sweep", "alphas": [0.5, 1.0]},
                                     {"kind": "heldout"}], trials=4, heldout_trials=2)
    goal = write_goal(tmp_path / "goal_weak.safetensors", [1.0, 0.3, 1.0, 1.0])  # s1's baseline fails
    d["runtime"]["kwargs"]["goal"] = str(goal)
    d["checkpoints"]["goal"] = str(goal)
    summary = Audit(parse_plan(d), tmp_path / "run", report=False).run().to_json()
    assert summary["baseline"]["s1"]["sr"] == 0.0
    assert all(p["target_sr"] == 0.0 for p in summary["sweep"]["s1"])
    assert "s1" not in summary["alpha_star"] and "s0" in summary["alpha_star"]
    assert "s1" not in {r["target"] for r in summary["heldout"]}
    # its sweep controls were not rolled out (alpha 1.0 is the matrix's own condition, measured anyway)
    assert [p["mean_control_sr"] is None for p in summary["sweep"]["s1"]] == [True, False]
