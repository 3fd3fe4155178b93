"""Trained checkpoints of the embedded bank: the retrain oracle's data, the content-keyed cache, and
checkpoints that do not depend on where (or how many at once) they were trained."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from tvaudit.bank import build as build_mod
from tvaudit.bank.removal import Job, demo_set, ensure, job_dir, lookup, recipe_steps
from tvaudit.envs.metaworld import MetaWorldBackend
from tvaudit.policies.language import InstructionEmbeddings
from tvaudit.training.removal import RemovalRule


@pytest.fixture
def tiny(tiny_bank_cache, monkeypatch):
    cache, bank = tiny_bank_cache
    monkeypatch.setenv("TVAUDIT_CACHE", str(cache))
    shutil.rmtree(cache / "trained", ignore_errors=True)
    return bank


def _job(bank, method="neggrad", budgets=(3, 6), seed=0):
    rule = RemovalRule(lr=1e-3, batch_size=8, seed=seed).model_dump_json()
    return Job("unlearn", str(bank.root), method, "reach", budgets, rule, ("push",))


@pytest.mark.slow
def test_the_retrain_oracle_never_sees_a_row_of_its_target(tiny, tmp_path, monkeypatch):
    seen = []
    real_train = build_mod.train
    monkeypatch.setattr(build_mod, "train", lambda model, data, *a, **k: seen.append(data) or real_train(model, data, *a, **k))
    out = build_mod.retrain_goal(tiny, "reach", tmp_path / "oracle.safetensors")
    assert (tmp_path / "oracle.safetensors").is_file()
    assert set(out["demos"]) == {"mt10/push"}
    assert len(seen) == 1 + tiny.config.dagger_rounds  # the fine-tune and each DAgger round's training
    target_rows = {r.tobytes() for r in demo_set(tiny, ["reach"])[0].obs["state"]}
    reach = InstructionEmbeddings().get(build_mod.skill_prompts(MetaWorldBackend().suite("mt10"), "reach"))
    for data in seen:
        assert data.prompts.shape[0] == 1 and set(data.skill_id.tolist()) == {0}  # one skill: push
        assert not any(np.abs(data.prompts[0].numpy()[:, None] - reach[None]).sum(-1).min(0) == 0)
        assert not target_rows & {r.tobytes() for r in data.state.numpy()}  # demonstrations and DAgger states
    # and the goal recipe itself did see reach's rows: the check can fail
    assert target_rows & {r.tobytes() for r in demo_set(tiny, ["reach", "push"])[0].obs["state"]}


@pytest.mark.slow
def test_a_cached_job_is_not_trained_again_and_a_damaged_one_is(tiny, monkeypatch):
    job = _job(tiny)
    assert lookup(job) is None
    (paths, manifest), = ensure([job])
    assert sorted(paths) == [3, 6] and set(manifest["budgets"]) == {"3", "6"}
    assert manifest["identity"]["data"]["forget"]["skills"] == ["reach"]
    import tvaudit.bank.removal as removal

    calls = []
    real = removal.train_job
    monkeypatch.setattr(removal, "train_job", lambda j, log=None: calls.append(j) or real(j, log))
    assert ensure([job])[0][0] == paths and calls == []
    # a budget of the same run is one more file in the same directory; the others are kept
    longer = _job(tiny, budgets=(3, 6, 9))
    assert job_dir(longer) == job_dir(job)
    ensure([longer])
    assert len(calls) == 1 and lookup(job)[0] == paths
    paths[6].write_bytes(paths[6].read_bytes()[:-4] + b"\0\0\0\0")  # damaged: its hash no longer matches
    assert lookup(job) is None
    ensure([job])
    assert len(calls) == 2 and lookup(job) is not None
    # another seed is another job
    assert job_dir(_job(tiny, seed=1)) != job_dir(job)


@pytest.mark.slow
def test_checkpoints_are_bitwise_the_same_inline_and_on_worker_processes(tiny):
    jobs = [_job(tiny), _job(tiny, "graddiff"), Job("retrain", str(tiny.root), "retrain", "reach",
                                                      (recipe_steps(tiny.config),))]
    spawned = [m["budgets"] for _, m in ensure(jobs, workers=2)]
    shutil.rmtree(job_dir(jobs[0]).parent)
    inline = [m["budgets"] for _, m in ensure(jobs, workers=1)]
    for a, b in zip(spawned, inline):
        assert {n: e["sha256"] for n, e in a.items()} == {n: e["sha256"] for n, e in b.items()}
    # the checkpoints differ from theta_goal, and keep its keys
    from safetensors.torch import load_file

    goal, trained = load_file(str(tiny.goal)), load_file(str(lookup(jobs[0])[0][6]))
    assert set(goal) == set(trained) and any(not torch.equal(goal[k], trained[k]) for k in goal)


@pytest.mark.slow
def test_the_trainer_trains_in_the_background_once_per_run_and_raises_a_failed_job(tiny):
    from tvaudit.bank.removal import Trainer
    from tvaudit.errors import TvauditError

    job, shorter = _job(tiny, budgets=(3, 6)), _job(tiny, budgets=(6,))  # one run: the same directory
    trainer = Trainer(2)
    try:
        assert trainer.results([job, shorter]) == [None, None]  # started, not waited for
        assert list(trainer._running) == [job_dir(job)]  # the two are trained once
        while trainer.wait():
            pass
        (paths, manifest), (paths6, _) = trainer.results([job, shorter])
        assert sorted(paths) == [3, 6] and paths6 == {6: paths[6]}
        assert trainer.wait() is False  # nothing runs
        # a job that fails in its process raises here, in the driver
        diverges = Job("unlearn", str(tiny.root), "neggrad", "reach", (50,),
                       RemovalRule(lr=1e12, batch_size=8, grad_clip=None).model_dump_json(), ("push",))
        assert trainer.results([diverges]) == [None]
        with pytest.raises(TvauditError, match="not finite"):
            while trainer.wait():
                pass
    finally:
        trainer.close()
    # the same checkpoints as trained inline
    shutil.rmtree(job_dir(job))
    (inline, inline_manifest), = ensure([job], workers=1)
    assert {n: e["sha256"] for n, e in inline_manifest["budgets"].items()} == \
        {n: e["sha256"] for n, e in manifest["budgets"].items()}
