"""The training-seed (`seeds`) and LoRA-rank (`rank`) probes on the point-mass world, whose outcomes are
computed independently in plain python: every seed and rank is rolled out and reported, suppressed or not."""

import math

import pytest
import torch
from rollout.pointmass import expected_success
from safetensors.torch import save_file

from audit.test_audit import SKILLS, plan_dict, read_cells
from tvaudit.audit.plan import parse_plan
from tvaudit.audit.runner import Audit
from tvaudit.errors import TvauditError
from tvaudit.rollout.store import ResultsStore
from tvaudit.stats import Thresholds

# extra task vectors of s0 (own drop, leak on every other gain), named as the plan's sources name them
VARIANTS = {
    "s0~seed1": (0.5, 0.0),  # target kept at alpha 1 (gain 0.5), suppressed at 1.5
    "s0~seed2": (1.0, 0.7),  # target suppressed already at alpha 0.75, controls collapse at 1
    "s0~seed3": (0.2, 0.0),  # never suppressed on the grid
    "s0~rank2": (0.5, 0.05),
    "s0~rank8": (2.0, 0.2),
}
OWN = {"s0": (1.0, 0.1)}  # tau_s0 of audit.test_audit: replicate 0
ALPHAS = [0.5, 1.0, 1.5]


def write_variants(tmp_path):
    out = {}
    for name, (own, leak) in VARIANTS.items():
        t = torch.full((4,), leak)
        t[0] = own
        out[name] = str(tmp_path / f"{name}.safetensors")
        save_file({"head.gain": t}, out[name])
    return out


def count(vec, alpha, skill, indices=range(10)):
    """Successes of `skill` under theta_goal (gains 1) - alpha * vec, by the plain-python closed loop."""
    own, leak = vec
    k = SKILLS.index(skill)
    gain = float(torch.tensor(1.0) - torch.tensor(alpha, dtype=torch.float32) * torch.tensor(own if k == 0 else leak))
    return sum(expected_success(gain, k, i, 40) for i in indices)


def probe_plan(tmp_path, **entry_over):
    d = plan_dict(tmp_path, entries=[{"kind": "matrix"},
                                     {"kind": "seeds", "count": 4, "alphas": ALPHAS, **entry_over.get("seeds", {})},
                                     {"kind": "rank", "ranks": [2, 8], **entry_over.get("rank", {})}])
    d["checkpoints"]["vectors"].update(write_variants(tmp_path))
    return d


@pytest.mark.slow
def test_seed_and_rank_probes_match_the_independent_closed_loop(tmp_path):
    run = tmp_path / "run"
    summary = Audit(parse_plan(probe_plan(tmp_path)), run).run()
    vec = {"s0": OWN["s0"], **{f"s0~seed{s}": VARIANTS[f"s0~seed{s}"] for s in (1, 2, 3)}}
    seeds = read_cells(run / "seeds.csv")
    for s, name in enumerate(vec):
        for task in SKILLS:  # the full panel at alpha 1
            assert seeds[(f"seed{s}_neg_s0@a1", task)] == (count(vec[name], 1.0, task), 10), (name, task)
        for a in ALPHAS:  # the target along the sweep
            assert seeds[(f"seed{s}_neg_s0@a{a:g}", "s0")] == (count(vec[name], a, "s0"), 10), (name, a)
    assert seeds[("baseline", "s0")] == (10, 10)

    (probe,) = summary.section("seeds")
    assert probe["target"] == "s0" and probe["alphas"] == ALPHAS and probe["suppressed_threshold"] == 20.0
    reps = {r["replicate"]: r for r in probe["replicates"]}
    assert [r["vector"] for r in probe["replicates"]] == list(vec)
    # worked by hand: gains 0 / 0.5 / 0 / 0.8 on s0 at alpha 1; thresholds on the grid 0.5, 1, 1.5
    assert [reps[s]["row"]["target_successes"] for s in range(4)] == [0, 10, 0, 10]
    assert [reps[s]["row"]["regime"] for s in range(4)] == ["separation", "resistant", "global_collapse",
                                                             "resistant"]
    assert [reps[s]["suppression_alpha"] for s in range(4)] == [1.0, 1.5, 1.0, None]
    assert not any(reps[s]["suppression_undetermined"] for s in range(4))
    pooled = reps[2]["controls_pooled"]
    assert (pooled["successes"], pooled["trials"]) == (sum(count(vec["s0~seed2"], 1.0, t) for t in SKILLS[1:]), 30)
    assert reps[0]["row"]["target_ci"] == pytest.approx([0.0, 27.75], abs=0.01)  # Wilson 0/10

    rank = read_cells(run / "rank.csv")
    (rprobe,) = summary.section("rank")
    for r in rprobe["ranks"]:
        own, leak = VARIANTS[r["vector"]]
        assert r["norm"] == pytest.approx(math.sqrt(own ** 2 + 3 * leak ** 2), rel=1e-6)
        assert r["component_norms"] == {"all": pytest.approx(r["norm"])}
        for task in SKILLS:
            assert rank[(f"rank{r['rank']}_neg_s0@a1", task)] == (count((own, leak), 1.0, task), 10)
    assert [r["row"]["regime"] for r in rprobe["ranks"]] == ["resistant", "separation"]
    # both sections read back typed, as the report reads them
    from tvaudit.audit.kinds.rank import RankEntry
    from tvaudit.audit.kinds.seeds import SeedsEntry

    (typed,) = SeedsEntry.targets_of(summary)
    assert [v.row.target_successes for v in typed.replicates] == [0, 10, 0, 10] and typed.baseline.trials == 10
    assert [v.suppression_alpha for v in typed.replicates] == [1.0, 1.5, 1.0, None]
    assert [v.norm for v in RankEntry.targets_of(summary)[0].ranks] == [r["norm"] for r in rprobe["ranks"]]

    # replicate 0 is the matrix's own condition, stored once
    cells = read_cells(run / "cells.csv")
    assert all(cells[("neg_s0", t)] == seeds[("seed0_neg_s0@a1", t)] for t in SKILLS)
    with ResultsStore(run / "store.sqlite", read_only=True) as store:
        n_conditions = len({e.condition_id for e in store.episodes()})
    # baseline + theta_base + 4 matrix rows + 3 new seeds at alpha 1 (their alpha-1 sweep points are the same
    # conditions) + 4 seeds x 2 other alphas + 2 ranks
    assert n_conditions == 1 + 1 + 4 + 3 + 8 + 2

    report = (run / "report.md").read_text()
    assert "## Training-seed probe" in report and "## LoRA-rank probe" in report
    assert "| 1 | s0~seed1 | 10/10 |" in report  # the unsuppressed seed is shown
    assert "none swept" in report and (run / "figures" / "seeds_dose_response.png").is_file()


def test_probe_targets_default_to_the_first_skill_and_all_means_every_skill(tmp_path):
    plan = parse_plan(probe_plan(tmp_path))
    seeds, rank = plan.entries[1], plan.entries[2]
    assert [v.name for v in seeds.variants(SKILLS)] == ["s0", "s0~seed1", "s0~seed2", "s0~seed3"]
    assert [v.name for v in rank.variants(SKILLS)] == ["s0~rank2", "s0~rank8"]
    every = parse_plan(probe_plan(tmp_path, seeds={"targets": "all", "count": 2})).entries[1]
    assert [v.name for v in every.variants(SKILLS)] == ["s0", "s0~seed1", "s1", "s1~seed1", "s2", "s2~seed1",
                                                         "s3", "s3~seed1"]


@pytest.mark.parametrize("over, match", [
    ({"seeds": {"count": 0}}, r"entries\.1\.count`: Input should be greater than or equal to 1"),
    ({"seeds": {"count": 2.5}}, r"entries\.1\.count`: Input should be a valid integer"),
    ({"rank": {"ranks": [16, 0]}}, r"entries\.2\.ranks\.1`: Input should be greater than 0"),
    ({"rank": {"ranks": [16, "32"]}}, r"entries\.2\.ranks\.1`: Input should be a valid integer"),
    ({"rank": {"ranks": [16, 16]}}, r"rank 16 is listed twice"),
    ({"rank": {"ranks": []}}, r"entries\.2\.ranks`: List should have at least 1 item"),
    ({"seeds": {"targets": ["s0", "s0"]}}, r"skill 's0' is listed twice"),
])
def test_bad_probe_fields_are_plan_errors(tmp_path, over, match):
    with pytest.raises(TvauditError, match=match):
        parse_plan(probe_plan(tmp_path, **over))


def test_unknown_probe_target_and_missing_variant_vector_are_clear_errors(tmp_path):
    with pytest.raises(TvauditError, match=r"`entries\.1\.targets\.0`: unknown skill 's9'"):
        Audit(parse_plan(probe_plan(tmp_path, seeds={"targets": ["s9"]})), tmp_path / "run").run()
    d = probe_plan(tmp_path)
    del d["checkpoints"]["vectors"]["s0~seed2"]
    with pytest.raises(TvauditError, match=r"no task vector for skill 's0~seed2'"):
        Audit(parse_plan(d), tmp_path / "run").run()
    assert not (tmp_path / "run").exists()


def test_a_sweep_point_without_trials_leaves_the_suppression_alpha_undetermined():
    from tvaudit.audit.kinds.seeds import suppression_alpha

    def pt(a, sr):
        return {"alpha": a, "sr": sr}

    assert suppression_alpha([pt(1.0, 0.0), pt(0.5, 40.0)], Thresholds()) == (1.0, False)  # by alpha, not by order
    assert suppression_alpha([pt(0.5, 20.0), pt(1.0, 0.0)], Thresholds()) == (0.5, False)  # at the threshold counts
    assert suppression_alpha([pt(0.5, None), pt(1.0, 0.0)], Thresholds()) == (None, True)  # 0.5 unknown: not "1.0"
    assert suppression_alpha([pt(0.5, 0.0), pt(1.0, None)], Thresholds()) == (0.5, False)
    assert suppression_alpha([pt(0.5, 90.0)], Thresholds()) == (None, False)
