import numpy as np
import pytest
import torch

from tvaudit.training.bc import TrainSet, _row_sampler


def _data(sizes: dict[int, int]) -> TrainSet:
    """Skill s gets sizes[s] rows whose state[:, 0] is the row's position within its skill; rows interleaved."""
    parts = [(s, np.stack([np.full(39, float(k)) for k in range(n)]).astype(np.float32), np.zeros((n, 4), np.float32))
             for s, n in sizes.items()]
    data = TrainSet.build(np.zeros((max(sizes) + 1, 1, 384), np.float32), parts)
    perm = torch.randperm(len(data), generator=torch.Generator().manual_seed(1))  # the sampler must not assume sorted rows
    data.skill_id, data.state, data.action = data.skill_id[perm], data.state[perm], data.action[perm]
    return data


@pytest.mark.parametrize("sampling, share0", [("rows", 10 / 100), ("skills", 1 / 2)])
def test_row_sampler_weights(sampling, share0):
    # skill 0 has 10 rows, skill 2 has 90 (skill 1 has none and must never be drawn)
    data = _data({0: 10, 2: 90})
    n = 40_000
    idx = _row_sampler(data, sampling, torch.Generator().manual_seed(0))(n)
    sid = data.skill_id[idx]
    assert set(sid.tolist()) == {0, 2}
    share = float((sid == 0).float().mean())
    assert abs(share - share0) < 4 * np.sqrt(share0 * (1 - share0) / n)
    # within a skill, rows are uniform: each of skill 0's 10 rows gets a tenth of its draws
    within = torch.bincount(data.state[idx[sid == 0], 0].long(), minlength=10).float()
    expect = within.sum() / 10
    assert within.shape == (10,) and float((within - expect).abs().max()) < 5 * np.sqrt(expect)


def test_row_sampler_is_seeded():
    data = _data({0: 7, 1: 30})
    a = _row_sampler(data, "skills", torch.Generator().manual_seed(3))(256)
    b = _row_sampler(data, "skills", torch.Generator().manual_seed(3))(256)
    assert torch.equal(a, b) and int(a.max()) < len(data)


@pytest.mark.parametrize("head, lora", [("l1", False), ("discrete", False), ("flow", False), ("l1", True)])
def test_train_foreach_adamw_gives_the_per_tensor_loops_floats(monkeypatch, head, lora):
    """train() steps AdamW with foreach kernels; the bank's checkpoints were made with torch's per-tensor loop,
    so the two must give bitwise the same weights (fused AdamW, for one, does not)."""
    from tvaudit.bank.build import with_lora
    from tvaudit.policies.embedded import PolicyConfig, init_net
    from tvaudit.threads import torch_threads
    from tvaudit.training import bc

    rng = np.random.default_rng(0)
    parts = [(s, rng.normal(size=(64, 39)).astype(np.float32), rng.uniform(-1, 1, (64, 4)).astype(np.float32))
             for s in range(2)]
    data = TrainSet.build(rng.normal(size=(2, 2, 384)).astype(np.float32), parts)

    def trained(**adamw_kw):
        net = init_net(PolicyConfig(head=head, width=32, proprio_width=8, head_width=32, bins=256), 42)
        if lora:
            torch.manual_seed(5)
            net = with_lora(net, 4, 8.0)
        adamw = torch.optim.AdamW
        with monkeypatch.context() as m, torch_threads(1):
            m.setattr(bc.torch.optim, "AdamW", lambda *a, **k: adamw(*a, **{**k, **adamw_kw}))
            bc.train(net, data, 60, 2e-3, 32, 3, "skills")
        return {k: v.clone() for k, v in net.state_dict().items()}

    ours, loop = trained(), trained(foreach=False)
    assert ours.keys() == loop.keys()
    assert all(torch.equal(ours[k], loop[k]) for k in ours)
    assert any(not torch.equal(ours[k], v) for k, v in trained(foreach=False, fused=True).items())  # the check can fail
