import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from tvaudit.bank import BankConfig, build_bank, evaluate_bank, load_bank, open_bank
from tvaudit.bank import build as build_mod
from tvaudit.bank import config as config_mod
from tvaudit.errors import TvauditError
from tvaudit.policies.embedded import load_net


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def tiny(cache):
    mp = pytest.MonkeyPatch()
    mp.setenv("TVAUDIT_CACHE", str(cache))
    try:
        yield build_bank(config=BankConfig.tiny(), workers=2)  # goal and experts in two spawned processes
    finally:
        mp.undo()


@pytest.mark.slow
def test_tiny_bank_structure(tiny):
    assert tiny.skills == ["reach", "push"]
    for path in [tiny.base, tiny.goal, *tiny.dense_experts.values(), *tiny.vectors.values()]:
        assert path.is_file()
    for skill, d in tiny.experts.items():
        cfg = json.loads((d / "adapter_config.json").read_text())
        assert cfg["r"] == 4 and (d / "adapter_model.safetensors").is_file()
        assert set(cfg["modules_to_save"]) == {"action_head", "proprio_projector"}
    m = tiny.manifest
    for field in ("config", "seeds", "demos", "loss", "versions", "files", "dagger_success", "timing_s"):
        assert field in m
    assert m["seeds"] == {"init_seed": 42, "seed": 0}
    assert all(len(v) >= 1 for k, v in m["loss"].items())
    assert set(m["demos"]) == {"pretrain/door-close", "pretrain/reach-wall", "mt10/reach", "mt10/push"}


@pytest.mark.slow
def test_expert_is_a_real_peft_adapter_and_tau_is_expert_minus_base(tiny):
    from peft import PeftModel

    base = load_file(str(tiny.base))
    for skill in tiny.skills:
        model = PeftModel.from_pretrained(load_net(tiny.base), str(tiny.experts[skill]))
        merged = model.merge_and_unload().state_dict()
        dense = load_file(str(tiny.dense_experts[skill]))
        assert set(merged) == set(dense) == set(base)
        for k in dense:
            torch.testing.assert_close(merged[k], dense[k], rtol=0, atol=1e-6)
        tau = load_file(str(tiny.vectors[skill]))
        assert set(tau) <= set(base)
        for k in base:
            expected = dense[k] - base[k]
            if k in tau:
                torch.testing.assert_close(tau[k], expected, rtol=0, atol=1e-6)
            else:  # outside the LoRA targets and modules_to_save the expert equals the base
                assert torch.equal(dense[k], base[k]), k
        # LoRA really moved the vlm blocks, and the fully trained head moved too
        assert tau["vlm.blocks.0.fc1.weight"].abs().max() > 0
        assert any(tau[k].abs().max() > 0 for k in tau if k.startswith("action_head."))


@pytest.mark.slow
def test_policies_and_weights_keys(tiny):
    for which in ["goal", "base", *tiny.skills]:
        policy = tiny.policy(which)
        ckpt = load_file(str(tiny.checkpoint(which)))
        assert set(policy.weights()) == set(ckpt)
        out = policy.predict({"state": np.zeros((2, 39), np.float32)}, ["reach the red goal position"] * 2)
        assert out.shape == (2, 1, 4)
    with pytest.raises(TvauditError, match="choose goal, base or a skill: reach, push"):
        tiny.policy("door-open")


@pytest.mark.slow
def test_second_build_is_a_no_op_and_damage_is_rebuilt(tiny, cache, monkeypatch):
    monkeypatch.setenv("TVAUDIT_CACHE", str(cache))
    monkeypatch.setattr(build_mod.Builder, "run", lambda self, workers: pytest.fail("rebuilt a cached bank"))
    again = build_bank(config=BankConfig.tiny())
    assert again.root == tiny.root and again.manifest == tiny.manifest
    assert load_bank(config=BankConfig.tiny()).root == tiny.root
    assert open_bank(tiny.root).config == BankConfig.tiny()
    # a damaged file: load refuses, build rebuilds (deterministically: the same bytes again)
    raw = bytearray(tiny.goal.read_bytes())
    raw[-4:] = b"\x00\x00\xc0\x7f"
    tiny.goal.write_bytes(bytes(raw))
    with pytest.raises(TvauditError, match="damaged"):
        load_bank(config=BankConfig.tiny())
    monkeypatch.undo()
    monkeypatch.setenv("TVAUDIT_CACHE", str(cache))
    rebuilt = build_bank(config=BankConfig.tiny())
    assert rebuilt.manifest["files"] == tiny.manifest["files"]  # CPU training is deterministic for a seed


@pytest.mark.slow
def test_same_bank_for_any_number_of_workers(tiny, tmp_path, monkeypatch):
    monkeypatch.setenv("TVAUDIT_CACHE", str(tmp_path))
    inline = build_bank(config=BankConfig.tiny(), workers=1)
    assert inline.root.name == tiny.root.name and inline.root != tiny.root
    assert inline.manifest["files"] == tiny.manifest["files"]  # every file byte for byte, checkpoints included
    assert inline.manifest["demos"] == tiny.manifest["demos"]  # generated inline here, on the workers there
    assert inline.manifest["loss"] == tiny.manifest["loss"]
    assert inline.manifest["dagger_success"] == tiny.manifest["dagger_success"]
    with pytest.raises(TvauditError, match="workers must be >= 1"):
        build_bank(config=BankConfig.tiny(), workers=0, force=True)


@pytest.mark.slow
def test_banks_of_one_head_share_theta_base(tiny, cache, tmp_path, monkeypatch):
    monkeypatch.setenv("TVAUDIT_CACHE", str(cache))
    lines = []
    button = build_bank(config=BankConfig.tiny("button"), log=lines.append)  # the mt10 bank's theta_base, reused
    shared = cache / "banks" / "bases" / button.manifest["base_shared"]
    assert button.manifest["base_shared"] == tiny.manifest["base_shared"] and shared.is_dir()
    assert any("theta_base: trained before, for bank " + tiny.root.name in line for line in lines)
    assert not any("theta_base: BC" in line for line in lines)
    # the same bank built where no theta_base is shared: every file, demonstration and loss curve the same
    monkeypatch.setenv("TVAUDIT_CACHE", str(tmp_path))
    lines.clear()
    alone = build_bank(config=BankConfig.tiny("button"), log=lines.append)
    assert any("theta_base: BC" in line for line in lines)
    assert alone.manifest["files"] == button.manifest["files"]
    for key in ("demos", "embeddings", "loss", "dagger_success"):
        assert alone.manifest[key] == button.manifest[key]
    # another base recipe is another theta_base; a damaged shared one is trained again, and replaced
    assert config_mod.base_key(BankConfig.tiny().model_copy(update={"base_steps": 21}), ["door-close", "reach-wall"]) \
        != tiny.manifest["base_shared"].removeprefix("l1-")
    monkeypatch.setenv("TVAUDIT_CACHE", str(cache))
    (shared / "base.safetensors").write_bytes(b"damaged")
    lines.clear()
    again = build_bank(config=BankConfig.tiny("button"), log=lines.append, force=True)
    assert any("theta_base: BC" in line for line in lines) and again.manifest["files"] == button.manifest["files"]
    assert (shared / "base.safetensors").read_bytes() == tiny.base.read_bytes()


@pytest.mark.slow
def test_eval_rows_and_wilson(tiny):
    rows = evaluate_bank(tiny, init_indices=range(0, 1))
    assert [(r.model, r.skill) for r in rows] == [
        ("goal", "reach"), ("goal", "push"), ("base", "reach"), ("base", "push"), ("expert", "reach"), ("expert", "push")]
    for r in rows:
        assert r.trials == 1 and r.max_steps == 300
        z = 1.959963984540054  # Wilson by hand
        p, n = r.successes / r.trials, r.trials
        centre, half = (p + z * z / (2 * n)) / (1 + z * z / n), z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
        assert r.ci == pytest.approx((100 * max(0, centre - half), 100 * min(1, centre + half)))  # percent, clamped


@pytest.mark.slow
def test_merged_goal_is_base_plus_sum_of_vectors(cache, monkeypatch, tiny):
    monkeypatch.setenv("TVAUDIT_CACHE", str(cache))
    merged = build_bank(config=BankConfig.tiny(goal="merged"))
    base, goal = load_file(str(merged.base)), load_file(str(merged.goal))
    taus = [load_file(str(p)) for p in merged.vectors.values()]
    for k in base:
        expected = base[k] + sum(t[k] for t in taus if k in t) if any(k in t for t in taus) else base[k]
        torch.testing.assert_close(goal[k], expected, rtol=0, atol=1e-6)
    # everything before the goal is shared with the multitask bank: same base, same experts
    for k, v in load_file(str(tiny.base)).items():
        assert torch.equal(v, base[k])


def test_bad_config_names(tmp_path, monkeypatch):
    monkeypatch.setenv("TVAUDIT_CACHE", str(tmp_path))
    with pytest.raises(TvauditError, match="known suites"):
        build_bank(suite="mt11")
    with pytest.raises(TvauditError, match="known skills"):
        build_bank(config=BankConfig(skills=("reach", "fly")))
    with pytest.raises(TvauditError, match="bad bank config.*goal"):
        build_bank(goal="averaged")
    with pytest.raises(TvauditError, match="cannot be 'pretrain'"):
        build_bank(suite="pretrain")
    with pytest.raises(TvauditError, match="is not built"):
        load_bank(config=BankConfig.tiny(head="flow"))
    assert not any(tmp_path.rglob("*.safetensors"))


def test_unwritable_cache(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("TVAUDIT_CACHE", str(blocker / "x"))
    with pytest.raises(TvauditError, match="not writable"):
        build_bank(config=BankConfig.tiny())


@pytest.mark.slow
def test_cli_build_info_eval(tiny, cache, monkeypatch):
    from tvaudit.cli import app

    monkeypatch.setenv("TVAUDIT_CACHE", str(cache))
    runner = CliRunner()
    res = runner.invoke(app, ["bank", "build", "--config", "tiny"])
    assert res.exit_code == 0, res.output
    assert str(tiny.root) in res.output
    res = runner.invoke(app, ["bank", "info", "--config", "tiny"])
    assert res.exit_code == 0 and "experts/reach" in res.output
    res = runner.invoke(app, ["bank", "eval", "--config", "tiny", "--indices", "0-0", "--json", str(cache / "rows.json")])
    assert res.exit_code == 0, res.output
    rows = json.loads((cache / "rows.json").read_text())
    assert len(rows) == 6 and {r["model"] for r in rows} == {"goal", "base", "expert"}
    above = [r["skill"] for r in rows if r["model"] == "base" and r["successes"] / r["trials"] > 0.2]
    assert (f"theta_base is NOT task-naive on: {', '.join(above)}" if above else "theta_base is task-naive here") \
        in " ".join(res.output.split())
    res = runner.invoke(app, ["bank", "eval", "--config", "tiny", "--indices", "5-2"])
    assert res.exit_code != 0 and "need 0 <= a <= b" in str(res.exception)


@pytest.mark.slow
def test_dagger_keeps_the_best_measured_round(tmp_path, monkeypatch):
    """With the rollout success forced to fall after round 0, the goal keeps its pre-DAgger weights: the same
    tensors as a bank built with no DAgger training at all; forced to rise, it keeps the trained ones."""
    monkeypatch.setenv("TVAUDIT_CACHE", str(tmp_path))
    real = build_mod.relabel_round

    def scripted(rates):
        def relabel(backend, suite, skills, policy, round_, episodes, relabel):
            data, _ = real(backend, suite, skills, policy, round_, episodes, relabel)
            return data, {s: rates[round_] for s in skills}
        return relabel

    cfg = BankConfig.tiny()
    no_training = build_bank(config=cfg.model_copy(update={"dagger_rounds": 0}), workers=1)
    monkeypatch.setattr(build_mod, "relabel_round", scripted([1.0, 0.0]))
    falls = build_bank(config=cfg, workers=1, force=True)
    assert falls.manifest["dagger_selected"] == {"goal": 0, "expert/reach": 0, "expert/push": 0}
    assert falls.manifest["dagger_success"]["goal"] == [{"reach": 1.0, "push": 1.0}, {"reach": 0.0, "push": 0.0}]
    kept, bc_only = load_file(str(falls.goal)), load_file(str(no_training.goal))
    assert all(torch.equal(kept[k], bc_only[k]) for k in kept)
    monkeypatch.setattr(build_mod, "relabel_round", scripted([0.0, 0.5]))
    rises = build_bank(config=cfg, workers=1, force=True)
    assert rises.manifest["dagger_selected"]["goal"] == 1
    trained = load_file(str(rises.goal))
    assert any(not torch.equal(trained[k], bc_only[k]) for k in trained)


def test_every_preset_is_a_plan_choice():
    from typing import get_args

    from tvaudit.audit.plan import BankSource
    from tvaudit.bank.config import PRESETS, QUICK_SKILLS

    assert set(get_args(BankSource.model_fields["config"].annotation)) == set(PRESETS)
    assert PRESETS["default"]("mt10", "l1", "multitask") == BankConfig()  # the full bank's key is unchanged
    quick = PRESETS["quick"]("mt10", "flow", "multitask")
    assert quick.skills == QUICK_SKILLS["mt10"] and len(quick.skills) == 4 and quick.policy.head == "flow"
    assert PRESETS["quick"]("button", "l1", "multitask").skills is None  # the whole (four-skill) suite


@pytest.mark.slow
def test_the_manifest_records_theta_bases_success_on_the_suite(tiny):
    """The task-naive check at build time is theta_base's own episodes, the same as `bank eval` rolls out on the
    selection states, and the skills above the suppression threshold are listed."""
    m = tiny.manifest
    rows = {r.skill: (r.successes, r.trials) for r in evaluate_bank(tiny, models=("base",))}
    assert {s: tuple(v) for s, v in m["base_success"].items()} == rows and all(n == 20 for _, n in rows.values())
    assert m["base_not_naive"] == [s for s, (x, n) in rows.items() if 100 * x / n > 20]
    assert "base_check" in m["timing_s"]


def test_the_default_bank_trains_theta_base_on_the_naive_pretrain_set(tmp_path):
    from tvaudit.envs.metaworld_suites import NAIVE_PRETRAIN

    builder = build_mod.Builder(BankConfig(), tmp_path, lambda _m: None)
    assert builder.pretrain == list(NAIVE_PRETRAIN) and builder.manifest["pretrain_skills"] == list(NAIVE_PRETRAIN)
    assert build_mod.Builder(BankConfig.tiny(), tmp_path, lambda _m: None).pretrain == ["door-close", "reach-wall"]


def test_bank_eval_names_the_skills_theta_base_is_not_naive_on():
    from tvaudit.bank.evaluate import EvalRow
    from tvaudit.cli.bank_cmd import naive_line

    def row(model, skill, x):
        return EvalRow(model, skill, x, 20, None, 0.0, 300)

    # 4/20 = 20 % is still suppressed (inclusive); 5/20 and 19/20 are not; the goal's rows do not count
    rows = [row("goal", "reach", 20), row("base", "reach", 4), row("base", "push", 5), row("base", "drawer-close", 19)]
    assert naive_line(rows) == ("theta_base is NOT task-naive on: push, drawer-close (above 20%); an audit shows "
                                "b_base beside their rows")
    assert naive_line(rows[:2]) == "theta_base is task-naive here: at or below 20% on every skill"
