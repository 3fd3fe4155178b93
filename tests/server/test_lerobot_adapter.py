"""What of the LeRobot adapter runs without lerobot: config reading, observation mapping, isolation."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys

import numpy as np
import pytest

from tvaudit.envs.libero import AGENTVIEW, PROPRIO, WRIST
from tvaudit.errors import TvauditError
from tvaudit.policies.adapters.lerobot import LeRobotVLAPolicy, camera_map, obs_spec, read_config, to_batch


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
    with pytest.raises(TvauditError, match="need the `lerobot` package .* Python >= 3.12"):
        LeRobotVLAPolicy.load(write_config(tmp_path, LIBERO_FEATURES))


def test_nothing_else_imports_the_lerobot_adapter():
    code = (
        "import sys, tvaudit.cli, tvaudit.policies.server, tvaudit.policies.client, tvaudit.policies.adapters.oft, "
        "tvaudit.envs.libero; print('tvaudit.policies.adapters.lerobot' in sys.modules, 'lerobot' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"]
