"""What of the LeRobot adapter runs without lerobot: config reading, observation mapping, per-slot noise,
load checks, isolation. scripts/lerobot_real.py runs it with lerobot 0.4.2's real pi0.5 and SmolVLA."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from tvaudit.envs.libero import AGENTVIEW, PROPRIO, WRIST
from tvaudit.errors import TvauditError
from tvaudit.policies.adapters.lerobot import (
    LeRobotVLAPolicy,
    camera_map,
    fill_from_checkpoint,
    obs_spec,
    read_config,
    slot_noise,
    to_batch,
)
from tvaudit.weights import DictSource


def write_config(root, features, type_="pi05"):
    (root / "config.json").write_text(json.dumps({"type": type_, "n_action_steps": 10, "input_features": features}))
    return root


LIBERO_FEATURES = {  # what LeRobot's LIBERO policies declare
    "observation.images.image": {"type": "VISUAL", "shape": [3, 256, 256]},
    "observation.images.image2": {"type": "VISUAL", "shape": [3, 256, 256]},
    "observation.state": {"type": "STATE", "shape": [8]},
}


def test_cameras_and_state_are_matched_from_the_config(tmp_path):
    config = read_config(write_config(tmp_path, LIBERO_FEATURES))
    assert camera_map(config) == {"observation.images.image": AGENTVIEW, "observation.images.image2": WRIST}
    assert obs_spec(config) == {AGENTVIEW: ((256, 256, 3), "uint8"), WRIST: ((256, 256, 3), "uint8"), PROPRIO: ((8,), "float32")}


def test_batch_is_float_chw_in_unit_range_with_task(tmp_path):
    config = read_config(write_config(tmp_path, {
        "observation.images.front": {"type": "VISUAL", "shape": [3, 2, 2]},
        "observation.images.wrist_cam": {"type": "VISUAL", "shape": [3, 2, 2]},
        "observation.state": {"type": "STATE", "shape": [8]}}, type_="smolvla"))
    agent = np.zeros((1, 2, 2, 3), np.uint8)
    agent[0, 0, 1] = [255, 51, 0]  # row 0, col 1
    obs = {AGENTVIEW: agent, WRIST: np.full((1, 2, 2, 3), 102, np.uint8), PROPRIO: np.arange(8, dtype=np.float64)[None]}
    batch = to_batch(obs, ["put the bowl on the stove"], config)
    front = batch["observation.images.front"]
    assert tuple(front.shape) == (1, 3, 2, 2) and str(front.dtype) == "torch.float32"
    np.testing.assert_allclose(front[0, :, 0, 1].numpy(), [1.0, 0.2, 0.0], atol=1e-7)
    np.testing.assert_allclose(batch["observation.images.wrist_cam"].numpy(), 0.4, atol=1e-7)
    assert batch["observation.state"].numpy().tolist() == [list(range(8))]
    assert batch["task"] == ["put the bowl on the stove"]


def test_bad_dirs_are_named(tmp_path):
    with pytest.raises(TvauditError, match="policy type 'act' is not one of"):
        read_config(write_config(tmp_path, LIBERO_FEATURES, type_="act"))
    three = dict(LIBERO_FEATURES, **{"observation.images.top": {"type": "VISUAL", "shape": [3, 8, 8]}})
    with pytest.raises(TvauditError, match="cannot match the policy's image inputs"):
        camera_map(read_config(write_config(tmp_path, three)))
    bad_state = dict(LIBERO_FEATURES, **{"observation.state": {"type": "STATE", "shape": [9]}})
    with pytest.raises(TvauditError, match="observation.state is 9-d"):
        obs_spec(read_config(write_config(tmp_path, bad_state)))


@pytest.mark.skipif(importlib.util.find_spec("lerobot") is not None, reason="lerobot is installed: load() would run")
def test_without_lerobot_load_says_what_to_install(tmp_path):
    with pytest.raises(TvauditError, match=r"need the `lerobot` package .*scripts/lerobot_real\.py"):
        LeRobotVLAPolicy.load(write_config(tmp_path, LIBERO_FEATURES))


def test_nothing_else_imports_the_lerobot_adapter():
    code = (
        "import sys, tvaudit.cli, tvaudit.policies.server, tvaudit.policies.client, tvaudit.policies.adapters.oft, "
        "tvaudit.envs.libero; print('tvaudit.policies.adapters.lerobot' in sys.modules, 'lerobot' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"]


def test_slot_noise_comes_from_each_slots_own_seed():
    streams: list[torch.Generator] = []
    got = slot_noise(streams, [5, 9], [1, 0, 1], (3, 2))
    g5, g9 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(9)
    first9 = torch.randn((3, 2), generator=g9)
    assert torch.equal(got[0], first9)  # slot 1 is seeded by seeds[1] = 9
    assert torch.equal(got[1], torch.randn((3, 2), generator=g5))
    assert torch.equal(got[2], torch.randn((3, 2), generator=g9))  # slot 1's stream advanced
    assert not torch.equal(got[2], first9)
    assert torch.equal(slot_noise([], None, [2], (3, 2))[0], torch.randn((3, 2), generator=torch.Generator().manual_seed(2)))
    with pytest.raises(TvauditError, match="slot 2 was not started by reset"):
        slot_noise([], [5, 9], [2], (3, 2))


class _Inner:
    """Stands in for a LeRobot policy object (not for lerobot): its actions are its noise plus the state."""

    class config:  # noqa: N801 - attribute access like a lerobot config
        chunk_size, max_action_dim = 6, 9

    def __init__(self):
        self.weight = torch.nn.Parameter(torch.zeros(2))
        self.resets, self.noise_shapes = 0, []

    def parameters(self):
        return iter([self.weight])

    def reset(self):
        self.resets += 1

    def state_dict(self, keep_vars=False):
        return {"model.w": self.weight}

    def predict_action_chunk(self, batch, noise=None):
        self.noise_shapes.append(tuple(noise.shape))
        return noise[:, :, :7] + batch["observation.state"][:, None, :7]


def _adapter(tmp_path):
    config = read_config(write_config(tmp_path, LIBERO_FEATURES))  # n_action_steps 10 > chunk_size 6: clipped below
    config["n_action_steps"] = 4
    return LeRobotVLAPolicy(_Inner(), lambda b: b, lambda a: a, config, ["model.w"])


def _obs(batch):
    return {AGENTVIEW: np.zeros((batch, 256, 256, 3), np.uint8), WRIST: np.zeros((batch, 256, 256, 3), np.uint8),
            PROPRIO: np.arange(batch * 8, dtype=np.float32).reshape(batch, 8)}


def test_predict_draws_each_rows_noise_from_its_slot(tmp_path):
    policy = _adapter(tmp_path)
    assert policy.stochastic and policy.chunk_size == 4
    policy.reset(seeds=[11, 22, 33])
    obs = _obs(2)
    out = policy.predict(obs, ["a", "b"], slots=[2, 0])
    assert policy.policy.noise_shapes == [(2, 6, 9)]  # the policy's own chunk x max_action_dim
    for row, seed in ((0, 33), (1, 11)):
        noise = torch.randn((6, 9), generator=torch.Generator().manual_seed(seed))
        want = noise[:4, :7].numpy() + obs[PROPRIO][row, :7]
        np.testing.assert_array_equal(out[row], want)
    policy.reset(seeds=[33])  # the same episode alone in its batch gets the same actions
    alone = policy.predict({k: v[:1] for k, v in obs.items()}, ["a"])
    np.testing.assert_array_equal(alone[0], out[0])
    assert policy.policy.resets == 2
    with pytest.raises(TvauditError, match="1 slots for 2 rows"):
        policy.predict(obs, ["a", "b"], slots=[0])


def test_weights_are_filled_from_the_file_and_proven(tmp_path):
    embed = torch.zeros(3, 2)  # built without init
    live = {"model.embed.weight": embed, "model.lm_head.weight": embed, "model.b": torch.zeros(2)}  # lm_head tied
    saved = {"model.lm_head.weight": torch.arange(6.0).reshape(3, 2), "model.b": torch.ones(2)}  # saved once
    assert fill_from_checkpoint(live, DictSource(saved), tmp_path) == ["model.b", "model.lm_head.weight"]
    assert torch.equal(live["model.embed.weight"], saved["model.lm_head.weight"]) and live["model.b"].tolist() == [1, 1]
    with pytest.raises(TvauditError, match=r"model.b is \(2,\) torch.bfloat16 in model.safetensors, \(2,\) torch.float32"):
        fill_from_checkpoint(live, DictSource({**saved, "model.b": torch.ones(2, dtype=torch.bfloat16)}), tmp_path)
    with pytest.raises(TvauditError, match="model.embed.weight does not hold its model.safetensors value"):
        fill_from_checkpoint(live, DictSource({**saved, "model.embed.weight": torch.ones(3, 2)}), tmp_path)
    untied = dict(live, **{"model.embed.weight": torch.zeros(3, 2)})
    with pytest.raises(TvauditError, match=r"1 tensors model.safetensors lacks, e.g. \['model.embed.weight'\]"):
        fill_from_checkpoint(untied, DictSource(saved), tmp_path)
    with pytest.raises(TvauditError, match=r"no parameters \['model.c'\]"):
        fill_from_checkpoint(live, DictSource({**saved, "model.c": torch.ones(1)}), tmp_path)
