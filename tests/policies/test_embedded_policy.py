import json

import numpy as np
import pytest
import torch
from safetensors import safe_open

from tvaudit.errors import TvauditError
from tvaudit.policies.embedded import (
    EmbeddedModel,
    EmbeddedPolicy,
    PolicyConfig,
    actions_to_bins,
    bins_to_actions,
    init_net,
    read_config,
    save_checkpoint,
)
from tvaudit.policies.language import EMBED_DIM, InstructionEmbeddings
from tvaudit.policies.models import DemoBatch, HiddenStateModel, LossModel

TINY = dict(width=16, depth=6, proprio_width=8, head_width=16)


@pytest.fixture(scope="module")
def embeddings(tmp_path_factory):
    return InstructionEmbeddings(tmp_path_factory.mktemp("emb"))


def _obs(b, seed=0):
    return {"state": np.random.default_rng(seed).uniform(-0.5, 1.0, size=(b, 39)).astype(np.float32)}


@pytest.mark.parametrize("head", ["l1", "discrete", "flow"])
def test_predict_shapes_and_batching(head, embeddings):
    policy = EmbeddedPolicy(init_net(PolicyConfig(head=head, **TINY), seed=1), seed=3, embeddings=embeddings)
    texts = ["open the door", "close the drawer", "open the door"]
    out = policy.predict(_obs(3), texts)
    assert out.shape == (3, 1, 4) and out.dtype == np.float32
    assert np.all(np.abs(out) <= 1.0)
    if head != "flow":  # deterministic heads: a row does not depend on the rest of the batch
        single = policy.predict({"state": _obs(3)["state"][1:2]}, texts[1:2])
        np.testing.assert_allclose(single[0], out[1], atol=1e-6)
    policy.reset()
    a = policy.predict(_obs(3), texts)
    policy.reset()
    b = policy.predict(_obs(3), texts)
    np.testing.assert_array_equal(a, b)  # flow noise restarts from the seed at reset()
    with pytest.raises(TvauditError, match=r"\[B, 39\]"):
        policy.predict({"state": np.zeros((2, 38), np.float32)}, texts[:2])


def test_key_names_and_hidden_states(embeddings):
    net = init_net(PolicyConfig(**TINY), seed=0)
    keys = list(net.state_dict())
    assert {k.split(".")[0] for k in keys} == {"vlm", "proprio_projector", "action_head"}
    blocks = {int(k.split(".")[2]) for k in keys if k.startswith("vlm.blocks.")}
    assert blocks == set(range(6))
    assert {k for k in keys if k.startswith("vlm.") and not k.startswith("vlm.blocks.")} == {
        "vlm.lang_proj.weight", "vlm.lang_proj.bias", "vlm.state_proj.weight", "vlm.state_proj.bias", "vlm.norm.weight", "vlm.norm.bias"}
    model = EmbeddedModel(net, embeddings)
    assert isinstance(model, LossModel) and isinstance(model, HiddenStateModel)
    assert model.hidden_layers() == ["vlm.embed", *(f"vlm.blocks.{i}" for i in range(6)), "vlm.norm"]
    obs, words = _obs(2), ["reach the goal", "push the puck"]
    hidden = model.hidden_states(obs, words)
    assert list(hidden) == model.hidden_layers() and all(h.shape == (2, 16) for h in hidden.values())
    # by hand: the embedding, then each block on the previous state, then the final norm
    lang = torch.from_numpy(embeddings.get(words))
    h = net.vlm.lang_proj(lang) + net.vlm.state_proj(torch.from_numpy(obs["state"]))
    torch.testing.assert_close(hidden["vlm.embed"], h)
    for i, block in enumerate(net.vlm.blocks):
        h = block(h)
        torch.testing.assert_close(hidden[f"vlm.blocks.{i}"], h)
    torch.testing.assert_close(hidden["vlm.norm"], net.vlm.norm(h))
    assert list(model.hidden_states(obs, words, ["vlm.norm"])) == ["vlm.norm"]
    with pytest.raises(TvauditError, match="no hidden layer 'vlm.blocks.9'"):
        model.hidden_states(obs, words, ["vlm.blocks.9"])
    # the loss is the network's behaviour-cloning loss, differentiable in the checkpoint's keys
    batch = DemoBatch(obs, words, np.full((2, 4), 0.25, np.float32))
    loss = model.loss(batch)
    torch.testing.assert_close(loss, (net.action_head.net(net.features(lang, torch.from_numpy(obs["state"]))) - 0.25)
                               .abs().mean())
    loss.backward()
    assert {k for k, p in model.named_parameters() if p.grad is not None} == set(net.state_dict())
    assert EmbeddedPolicy(net, embeddings=embeddings).model().net is net  # a policy's model shares its weights


def test_checkpoint_round_trip_and_live_weights(tmp_path, embeddings):
    net = init_net(PolicyConfig(head="discrete", **TINY), seed=5)
    path = save_checkpoint(net, tmp_path / "p.safetensors")
    assert read_config(path) == net.cfg
    policy = EmbeddedPolicy.from_checkpoint(path, embeddings=embeddings)
    with safe_open(str(path), "pt") as f:
        ckpt_keys = set(f.keys())
        w = policy.weights()
        assert set(w) == ckpt_keys
        for k in ckpt_keys:
            torch.testing.assert_close(w[k], f.get_tensor(k), rtol=0, atol=0)
    # weights() is live: an in-place edit changes the policy's output, reverting restores it
    obs, texts = _obs(4), ["open the door"] * 4
    before = policy.predict(obs, texts)
    key = "action_head.net.4.bias"
    saved = w[key].clone()
    w[key].add_(torch.linspace(-50, 50, w[key].numel()))
    assert not np.array_equal(before, policy.predict(obs, texts))
    w[key].copy_(saved)
    np.testing.assert_array_equal(before, policy.predict(obs, texts))


def test_checkpoint_bytes_depend_only_on_weights_and_metadata(tmp_path):
    # the safetensors library writes header metadata in a random order (its issue #584): two saves of the
    # same weights gave different file hashes, hence other condition ids and cache keys for a rebuilt bank
    net = init_net(PolicyConfig(head="l1", **TINY), seed=3)
    meta = {f"key{i}": f"value {i}" for i in range(8)}
    saved = [save_checkpoint(net, tmp_path / f"{i}.safetensors", dict(sorted(meta.items(), reverse=bool(i % 2))))
             for i in range(4)]
    assert len({p.read_bytes() for p in saved}) == 1
    with safe_open(str(saved[0]), "pt") as f:
        assert f.metadata() == {**meta, "tvaudit.policy_config": net.cfg.model_dump_json()}
        for k, v in net.state_dict().items():
            torch.testing.assert_close(f.get_tensor(k), v, rtol=0, atol=0)
    header = saved[0].read_bytes()[8:8 + int.from_bytes(saved[0].read_bytes()[:8], "little")]
    names = list(json.loads(header)["__metadata__"])
    assert names == sorted(names)
    other = init_net(PolicyConfig(head="l1", **TINY), seed=4)
    assert save_checkpoint(other, tmp_path / "o.safetensors", meta).read_bytes() != saved[0].read_bytes()


@pytest.mark.parametrize("head", ["l1", "discrete", "flow"])
def test_config_inferred_without_metadata(head, tmp_path):
    # an edited checkpoint written by another tool may drop the header metadata
    from safetensors.torch import save_file

    cfg = PolicyConfig(head=head, **{**TINY, "depth": 7}, bins=16)
    net = init_net(cfg, seed=0)
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(tmp_path / "edited.safetensors"))
    want = cfg if head == "discrete" else cfg.model_copy(update={"bins": 256})  # bins only shape the discrete head
    assert read_config(tmp_path / "edited.safetensors") == want
    EmbeddedPolicy.from_checkpoint(tmp_path / "edited.safetensors")


def test_bad_checkpoint(tmp_path):
    from safetensors.torch import save_file

    save_file({"x": torch.zeros(2)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(TvauditError, match="not an embedded-policy checkpoint"):
        EmbeddedPolicy.from_checkpoint(tmp_path / "other.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"junk")
    with pytest.raises(TvauditError, match="not a readable safetensors"):
        EmbeddedPolicy.from_checkpoint(tmp_path / "junk.safetensors")


def test_discrete_binning_by_hand():
    a = torch.tensor([-1.0, -0.999, -0.5, 0.0, 0.00390625, 0.5, 0.999, 1.0, 1.7])
    idx = actions_to_bins(a, 256)
    # bin = floor((a + 1) * 128), clamped to [0, 255]
    assert idx.tolist() == [0, 0, 64, 128, 128, 192, 255, 255, 255]
    centres = bins_to_actions(idx, 256)
    assert centres.tolist() == [-1 + (i + 0.5) / 128 for i in idx.tolist()]
    inside = a.clamp(-1, 1)
    assert torch.all((centres - inside).abs() <= 1 / 256 + 1e-7)  # round trip within half a bin
    grid = bins_to_actions(torch.arange(256), 256)
    assert torch.equal(actions_to_bins(grid, 256), torch.arange(256))


def test_flow_integration_by_hand():
    net = init_net(PolicyConfig(head="flow", flow_steps=4, **TINY), seed=0)
    head = net.action_head
    c = torch.tensor([0.1, -0.2, 0.3, 0.05])
    head.velocity = lambda feat, x, t: c - 0.5 * x  # known field, so Euler has a closed form
    feat = torch.zeros(2, 24)
    x0 = torch.randn((2, 4), generator=torch.Generator().manual_seed(9))
    out = head.act(feat, x0)
    x = x0.clone()
    for _ in range(4):
        x = x + 0.25 * (c - 0.5 * x)
    torch.testing.assert_close(out, x.clamp(-1, 1))


@pytest.mark.parametrize("head", ["l1", "discrete", "flow"])
def test_each_head_learns_a_mapping(head):
    # a two-cluster regression problem every head must fit in a few hundred steps
    from tvaudit.training.bc import TrainSet, train

    torch.manual_seed(0)
    prompts = np.random.default_rng(0).normal(size=(2, 1, EMBED_DIM)).astype(np.float32)
    targets = np.array([[0.6, -0.4, 0.2, 0.8], [-0.7, 0.5, -0.1, -0.9]], np.float32)
    states = np.zeros((64, 39), np.float32)
    data = TrainSet.build(prompts, [(0, states, np.repeat(targets[:1], 64, 0)), (1, states, np.repeat(targets[1:], 64, 0))])
    net = init_net(PolicyConfig(head=head, **{**TINY, "head_width": 64}), seed=0)
    curve = train(net, data, steps=400, lr=3e-3, batch_size=64, seed=0, log_every=50)
    assert curve[-1] < curve[0]
    with torch.no_grad():
        feat = net.features(torch.from_numpy(prompts[:, 0]), torch.zeros(2, 39))
        pred = net.action_head.act(feat, torch.randn((2, 4), generator=torch.Generator().manual_seed(0)))
    assert (pred - torch.from_numpy(targets)).abs().max() < 0.15


def test_embedding_cache(tmp_path):
    emb = InstructionEmbeddings(tmp_path)
    v = emb.get(["open the door", "close the door"])
    assert v.shape == (2, EMBED_DIM)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-5)
    files = sorted(tmp_path.glob("*.npy"))
    assert len(files) == 2
    files[0].write_bytes(b"corrupt")  # a damaged entry is recomputed, not trusted
    again = InstructionEmbeddings(tmp_path).get(["open the door", "close the door"])
    np.testing.assert_allclose(again, v, atol=1e-6)
    assert np.load(files[0]).shape == (EMBED_DIM,)


def test_embedding_does_not_depend_on_its_batch_or_threads(tmp_path):
    """Encoded together with a longer instruction (padding) or alone under two torch threads: bitwise equal."""
    short, long = "open the door", "pick up the puck and place it at the goal behind the wall"
    together = InstructionEmbeddings(tmp_path / "a").get([short, long])
    torch.set_num_threads(2)
    try:
        alone = InstructionEmbeddings(tmp_path / "b").get([short])
    finally:
        torch.set_num_threads(1)
    np.testing.assert_array_equal(together[0], alone[0])


def test_flow_rows_depend_only_on_their_slot_seed_not_their_batch(embeddings):
    """A stochastic head's row is bitwise the same whichever rows share its call and in whatever order."""
    policy = EmbeddedPolicy(init_net(PolicyConfig(head="flow"), seed=0), seed=3, embeddings=embeddings)
    assert policy.stochastic
    obs = _obs(100, seed=1)
    words = [f"task {i % 3}" for i in range(100)]
    seeds = list(range(1000, 1100))
    policy.reset(seeds)
    full = policy.predict(obs, words)
    for order in (list(range(7)), [99, 3, 50], list(range(64, 100))):
        policy.reset(seeds)  # every slot's stream starts over
        part = policy.predict({"state": obs["state"][order]}, [words[i] for i in order], slots=order)
        np.testing.assert_array_equal(part, full[order])
    policy.reset([s + 1 for s in seeds])  # other episode seeds: other noise, other actions
    assert not np.array_equal(policy.predict(obs, words), full)
    policy.reset(seeds)  # the stream advances within an episode: the second query draws new noise
    first = policy.predict(obs, words)
    assert not np.array_equal(policy.predict(obs, words), first)


@pytest.mark.parametrize("head", ["l1", "discrete"])
def test_deterministic_heads_ignore_seeds(head, embeddings):
    policy = EmbeddedPolicy(init_net(PolicyConfig(head=head, **TINY), seed=0), embeddings=embeddings)
    assert not policy.stochastic
    obs = _obs(5)
    policy.reset([1, 2, 3, 4, 5])
    a = policy.predict(obs, ["x"] * 5)
    policy.reset([9, 9, 9, 9, 9])
    np.testing.assert_array_equal(policy.predict(obs, ["x"] * 5, slots=[0, 1, 2, 3, 4]), a)
