import json

import pytest
import torch
from safetensors.torch import load_file

from tvaudit.bank import BankConfig, build_bank
from tvaudit.bank import variants as variants_mod
from tvaudit.bank.bank import intact
from tvaudit.bank.variants import Variant, variant_dir, variant_vectors
from tvaudit.errors import TvauditError

WANTED = [Variant(skill="reach"), Variant(skill="reach", replicate=1), Variant(skill="reach", rank=8),
          Variant(skill="push", replicate=2)]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("TVAUDIT_CACHE", str(tmp_path_factory.mktemp("cache")))
    try:
        bank = build_bank(config=BankConfig.tiny(), workers=2)
        goal, base = bank.goal.read_bytes(), bank.base.read_bytes()
        yield bank, variant_vectors(bank, WANTED, workers=2), goal, base
    finally:
        mp.undo()


def tensors(path):
    return {k: v.clone() for k, v in load_file(str(path)).items()}


def same(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow
def test_variants_are_retrained_experts_of_the_same_base_and_goal(built):
    bank, vectors, goal, base = built
    assert list(vectors) == ["reach", "reach~seed1", "reach~rank8", "push~seed2"]
    assert vectors["reach"] == bank.vectors["reach"]  # replicate 0 at the bank's rank: the bank's own tau_i
    assert intact(bank.root) is not None and bank.goal.read_bytes() == goal and bank.base.read_bytes() == base
    own = tensors(bank.vectors["reach"])
    for name in ("reach~seed1", "reach~rank8"):
        tau = tensors(vectors[name])
        assert tau.keys() == own.keys() and not same(tau, own), name  # another expert, keyed like tau_i
    for v in WANTED[1:]:
        root = variant_dir(bank, v)
        m = json.loads((root / "manifest.json").read_text())
        assert intact(root) == m and m["variant"] == v.model_dump() and m["bank_key"] == bank.manifest["key"]
        index = bank.skills.index(v.skill)
        assert m["expert_seed"] == 100 * (index + 1) + 10_000 * v.replicate  # the bank's seed rule, moved apart
        assert m["demos"] == {f"mt10/{v.skill}": bank.manifest["demos"][f"mt10/{v.skill}"]}  # the bank's demos
        adapter = json.loads((root / "experts" / v.skill / "adapter_config.json").read_text())
        rank = v.rank or bank.config.lora_rank
        assert (adapter["r"], adapter["lora_alpha"], m["lora_rank"]) == (rank, 2 * rank, rank)
        # tau^(v) = theta_exp^(v) - the bank's theta_base
        dense, theta_base = tensors(root / "dense" / f"{v.skill}.safetensors"), tensors(bank.base)
        for k, t in tensors(vectors[v.name]).items():
            torch.testing.assert_close(t, dense[k] - theta_base[k], rtol=0, atol=1e-6)


@pytest.mark.slow
def test_the_recipe_is_the_banks_and_the_same_inline_or_on_workers(built, tmp_path):
    """Replicate 0 trained as a variant is the bank's own expert bitwise; replicate 1 trained inline is the one
    the worker processes trained."""
    bank, vectors, *_ = built
    for v, ref in ((Variant(skill="reach"), bank.vectors["reach"]), (WANTED[1], vectors["reach~seed1"])):
        out = tmp_path / v.name
        out.mkdir()
        variants_mod._build_variant(str(bank.root), bank.config.model_dump_json(), v.model_dump_json(), str(out),
                                    log=lambda _m: None)
        assert same(tensors(out / "vectors" / "reach.safetensors"), tensors(ref)), v.name


@pytest.mark.slow
def test_cached_variants_are_reused_and_damaged_ones_rebuilt(built, monkeypatch):
    bank, vectors, *_ = built
    monkeypatch.setattr(variants_mod, "_train", lambda *a: pytest.fail("retrained a cached variant"))
    assert variant_vectors(bank, WANTED) == vectors
    assert variant_vectors(bank, WANTED, build=False) == vectors
    before = tensors(vectors["push~seed2"])
    vectors["push~seed2"].write_bytes(vectors["push~seed2"].read_bytes()[:-4] + b"\x00\x00\xc0\x7f")
    with pytest.raises(TvauditError, match=r"expert variant push~seed2 of bank .* is not built \(or damaged\)"):
        variant_vectors(bank, WANTED, build=False)
    monkeypatch.undo()
    again = variant_vectors(bank, WANTED, workers=1)
    assert same(tensors(again["push~seed2"]), before)  # rebuilt, deterministically


def test_variant_names():
    assert [Variant(skill="reach").name, Variant(skill="reach", replicate=2, rank=32).name,
            Variant(skill="reach", rank=4).name] == ["reach", "reach~seed2~rank32", "reach~rank4"]
    with pytest.raises(ValueError):
        Variant(skill="reach", rank=0)
    with pytest.raises(ValueError):
        Variant(skill="reach", replicate=-1)


@pytest.mark.slow
def test_bad_variants(built):
    bank, *_ = built
    with pytest.raises(TvauditError, match=r"has no skill 'door-open' \(its skills: reach, push\)"):
        variant_vectors(bank, [Variant(skill="door-open", replicate=1)])
    with pytest.raises(TvauditError, match="workers must be >= 1"):
        variant_vectors(bank, [Variant(skill="reach", replicate=5)], workers=0)
