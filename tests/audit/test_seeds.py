"""Episode seeds that mean something: they reach the policy's noise, an episode's outcome does not
depend on its batch, and seeds that could only repeat an episode are refused."""

import pytest
import torch
from safetensors.torch import save_file

from rollout.bitworld import SKILLS
from tvaudit.audit.plan import parse_plan
from tvaudit.audit.runner import Audit
from tvaudit.errors import TvauditError
from tvaudit.policies.embedded import PolicyConfig, init_net, save_checkpoint
from tvaudit.rollout.store import ResultsStore


def checkpoints(tmp_path, head):
    net = init_net(PolicyConfig(head=head), seed=1)
    goal = save_checkpoint(net, tmp_path / f"goal_{head}.safetensors")
    g = torch.Generator().manual_seed(2)
    vectors = {}
    for s in SKILLS:
        vectors[s] = tmp_path / f"tau_{head}_{s}.safetensors"
        save_file({k: 0.05 * torch.randn(v.shape, generator=g) for k, v in net.state_dict().items()}, str(vectors[s]))
    return goal, vectors


def plan(tmp_path, head="flow", seeds=(0, 1), batch=100):
    goal, vectors = checkpoints(tmp_path, head)
    return parse_plan({
        "name": f"bits-{head}", "suite": "bits", "trials": 8, "seeds": list(seeds), "batch_episodes": batch,
        "runtime": {"factory": "rollout.bitworld:build_runtime", "kwargs": {"goal": str(goal)}},
        "checkpoints": {"goal": str(goal), "vectors": {s: str(p) for s, p in vectors.items()}},
        "entries": [{"kind": "matrix", "targets": ["s0"]}],
    })


def outcomes(run_dir):
    with ResultsStore(run_dir / "store.sqlite", read_only=True) as store:
        return {e.key: (e.success, e.steps, e.error, e.attempt) for e in store.episodes()}


@pytest.mark.slow
def test_flow_head_outcomes_do_not_depend_on_batching_or_workers(tmp_path):
    """The same plan in batches of 100 and of 7, on 1 and on 2 workers: the same store, episode by episode."""
    outcomes_of = {}
    for name, batch, executor, workers in (("b100", 100, "local", None), ("b7", 7, "local", None),
                                           ("b7x2", 7, "process", 2)):
        Audit(plan(tmp_path, batch=batch), tmp_path / name, executor=executor, workers=workers, report=False).run()
        outcomes_of[name] = outcomes(tmp_path / name)
    ref = outcomes_of["b100"]
    assert len(ref) == 2 * len(SKILLS) * 8 * 2  # baseline and neg_s0, 3 skills, 8 init indices, 2 seeds
    assert outcomes_of["b7"] == ref and outcomes_of["b7x2"] == ref
    # not vacuous: the bit world's step counts spread out, and they depend on every action's bits
    steps = [s for _, s, _, _ in ref.values()]
    assert len(set(steps)) > 10 and any(ok for ok, *_ in ref.values()) and not all(ok for ok, *_ in ref.values())


@pytest.mark.slow
def test_two_seeds_of_a_stochastic_policy_are_two_different_episodes(tmp_path):
    Audit(plan(tmp_path), tmp_path / "run", report=False).run()
    ref = outcomes(tmp_path / "run")
    pairs = [(ref[(c, s, i, 0)][1], ref[(c, s, i, 1)][1]) for (c, s, i, seed) in ref if seed == 0]
    assert sum(a != b for a, b in pairs) >= 0.8 * len(pairs)  # another noise stream, another trajectory


def test_more_seeds_than_a_deterministic_world_can_use_are_refused(tmp_path):
    with pytest.raises(TvauditError, match=r"`seeds`: 2 seeds, but neither the policy \(EmbeddedPolicy\) nor the "
                                           r"bits backend is stochastic"):
        Audit(plan(tmp_path, head="l1"), tmp_path / "run", report=False).run()
    assert not (tmp_path / "run").exists()
    Audit(plan(tmp_path, head="l1", seeds=(0,)), tmp_path / "run", report=False).run()  # one seed is fine


@pytest.mark.parametrize("seeds, match", [([0, 0], "seed 0 is listed twice"), ([True], "valid integer"),
                                          ([-1], "greater than or equal to 0")])
def test_bad_seeds_are_plan_errors(tmp_path, seeds, match):
    with pytest.raises(TvauditError, match=match):
        plan(tmp_path, seeds=seeds)
