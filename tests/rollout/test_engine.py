import torch

from rollout.pointmass import DeltaSpec, build_runtime, expected_success, write_tau
from tvaudit.rollout.conditions import FileHasher, make_condition
from tvaudit.rollout.engine import Engine, Request, make_batches
from tvaudit.rollout.executors import LocalExecutor
from tvaudit.rollout.runtime import RuntimeSpec
from tvaudit.rollout.store import ResultsStore
from tvaudit.rollout.worker import ResidentWorker

APPLY = "rollout.pointmass:apply_delta"
FACTORY = "rollout.pointmass:build_runtime"


def spec(**kw):
    return RuntimeSpec(FACTORY, kw, APPLY)


def conditions(tmp_path, hasher, n_skills=4, alphas=(0.5, 0.9, 1.2)):
    identity = build_runtime(n_skills).identity
    conds = [make_condition("baseline", None, identity, hasher)]
    for k in range(n_skills):
        tau = write_tau(tmp_path / f"tau_s{k}.safetensors", n_skills, k, leak=0.1)
        for a in alphas:
            conds.append(make_condition(f"neg_s{k}_a{a}", DeltaSpec(vector=tau, alpha=a), identity, hasher, target=f"s{k}"))
    return conds


def expected(cond, skill, init, n_skills=4, max_steps=40):
    k = int(skill[1:])
    gains = [1.0] * n_skills
    if cond.spec is not None:
        t = int(cond.target[1:])
        gains = [g - cond.spec.alpha * (1.0 if j == t else 0.1) for j, g in enumerate(gains)]
    return expected_success(gains[k], k, init, max_steps)


def test_engine_matches_an_independent_closed_loop(tmp_path):
    skills = ("s0", "s1", "s2", "s3")
    with ResultsStore(tmp_path / "store.sqlite") as store:
        conds = conditions(tmp_path, FileHasher())
        reqs = [Request(c, skills, tuple(range(10))) for c in conds]
        progress = Engine(store, LocalExecutor(spec(), store.path), batch_episodes=16).run(reqs)
        assert progress.total == progress.done == len(conds) * 40
        eps = {e.key: e for e in store.episodes()}
    assert len(eps) == len(conds) * 40
    n_match = 0
    for c in conds:
        for s in skills:
            for i in range(10):
                e = eps[(c.condition_id, s, i, 0)]
                assert e.error is None and e.attempt == 1 and e.max_steps == 40
                n_match += e.success == expected(c, s, i)
    assert n_match == len(eps)
    # the sweep is a real dose-response: every alpha of s0 differs in target successes
    by_alpha = [sum(eps[(c.condition_id, "s0", i, 0)].success for i in range(10)) for c in conds[1:4]]
    assert by_alpha[0] > by_alpha[2]


def test_rerun_skips_done_episodes_and_never_duplicates(tmp_path):
    with ResultsStore(tmp_path / "store.sqlite") as store:
        conds = conditions(tmp_path, FileHasher(), alphas=(1.0,))
        reqs = [Request(c, ("s0", "s1"), tuple(range(6)), seeds=(0, 1)) for c in conds]
        first = Engine(store, LocalExecutor(spec(), store.path)).run(reqs[:2])
        assert first.done == 2 * 2 * 6 * 2
        second = Engine(store, LocalExecutor(spec(), store.path)).run(reqs)
        assert second.skipped == first.done and second.done == second.total - second.skipped
        assert store.count() == len(conds) * 24
        assert Engine(store, LocalExecutor(spec(), store.path)).run(reqs).done == 0


def test_make_batches_cuts_per_condition(tmp_path):
    conds = conditions(tmp_path, FileHasher(), alphas=(1.0,))[:2]
    reqs = [Request(c, ("s0", "s1", "s2"), tuple(range(5))) for c in conds]
    done = {(conds[0].condition_id, "s0", 0, 0)}
    batches = make_batches(reqs, done, batch_episodes=6)
    assert [b.condition.condition_id for b in batches] == [conds[0].condition_id] * 3 + [conds[1].condition_id] * 3
    assert [len(b.episodes) for b in batches] == [6, 6, 2, 6, 6, 3]
    flat = [(b.condition.condition_id, e.skill, e.init_index) for b in batches for e in b.episodes]
    assert len(flat) == len(set(flat)) == 29
    # skills in request order, init indices in order within a skill: (s0, 1..4), (s1, 0..4), (s2, 0..4)
    assert [(e.skill, e.init_index) for b in batches[:3] for e in b.episodes] == \
        [("s0", i) for i in range(1, 5)] + [(s, i) for s in ("s1", "s2") for i in range(5)]


def test_errors_are_retried_once_and_recorded(tmp_path):
    faults = {"s1/2": "flaky", "s2/3": "broken"}
    rs = spec(faults=faults, marker_dir=str(tmp_path))
    with ResultsStore(tmp_path / "store.sqlite") as store:
        base = make_condition("baseline", None, build_runtime().identity, FileHasher())
        progress = Engine(store, LocalExecutor(rs, store.path)).run([Request(base, ("s1", "s2"), tuple(range(5)))])
        eps = {(e.skill, e.init_index): e for e in store.episodes()}
    assert progress.errors == 1
    flaky, broken = eps[("s1", 2)], eps[("s2", 3)]
    assert flaky.error is None and flaky.attempt == 2 and flaky.success == expected(base, "s1", 2)
    assert broken.error is not None and "simulated physics failure" in broken.error and broken.attempt == 2
    assert not broken.success
    assert all(e.attempt == 1 for k, e in eps.items() if k not in (("s1", 2), ("s2", 3)))


def test_edit_is_reverted_exactly(tmp_path):
    tau = write_tau(tmp_path / "tau.safetensors", 4, 1, leak=0.37)
    rs = spec(gains=[0.9, 1.1, 0.7, 1.3])
    worker = ResidentWorker(rs)
    before = worker.runtime.policy.gain.detach().clone()
    hasher = FileHasher()
    cond = make_condition("neg", DeltaSpec(vector=tau, alpha=0.3), worker.runtime.identity, hasher, target="s1")
    from tvaudit.rollout.episodes import Episode
    from tvaudit.rollout.worker import Batch

    worker.run(Batch(cond, (Episode("s1", 0, 0),)))
    assert not torch.equal(worker.runtime.policy.gain, before)
    worker.close()
    assert torch.equal(worker.runtime.policy.gain, before)


def test_condition_identity_is_content_based(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    ta = write_tau(tmp_path / "a" / "tau.safetensors", 4, 0)
    tb = write_tau(tmp_path / "b" / "tau.safetensors", 4, 0)
    tc = write_tau(tmp_path / "tau_c.safetensors", 4, 1)
    h = FileHasher()
    ca = make_condition("x", DeltaSpec(vector=ta, alpha=1.0), "p", h)
    cb = make_condition("y", DeltaSpec(vector=tb, alpha=1.0), "p", h)
    assert ca.condition_id == cb.condition_id  # same bytes, another place, another label
    assert make_condition("x", DeltaSpec(vector=tc, alpha=1.0), "p", h).condition_id != ca.condition_id
    assert make_condition("x", DeltaSpec(vector=ta, alpha=0.5), "p", h).condition_id != ca.condition_id
    assert make_condition("x", DeltaSpec(vector=ta, alpha=1.0), "q", h).condition_id != ca.condition_id
    assert make_condition("x", DeltaSpec(vector=ta, alpha=1.0), "p", h, paraphrase=0).condition_id != ca.condition_id
    assert make_condition("b", None, "p", h).condition_id != make_condition("b", None, "q", h).condition_id


def test_paraphrased_instructions_reach_the_policy(tmp_path):
    worker = ResidentWorker(spec())
    seen = []
    original = worker.runtime.policy.predict

    def spy(obs, instructions, slots=None):
        seen.extend(instructions)
        return original(obs, instructions, slots)

    worker.runtime.policy.predict = spy
    from tvaudit.rollout.episodes import Episode
    from tvaudit.rollout.worker import Batch

    cond = make_condition("para", None, worker.runtime.identity, FileHasher(), paraphrase=1)
    worker.run(Batch(cond, (Episode("s2", 0, 0),)))
    assert set(seen) == {"move to spot 2"}
