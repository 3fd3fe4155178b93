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
