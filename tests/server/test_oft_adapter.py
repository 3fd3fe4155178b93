"""The MergeVLA / OpenVLA-OFT adapter on a tiny synthetic checkpoint dir in the real layout.

The dir holds a custom HF model (config.json auto_map -> modeling file in the dir,
loaded as trust_remote_code would), a processor (preprocessor_config.json auto_map),
DDP-saved action head / proprio projector .pt files and dataset_statistics.json.
The tiny model follows the OFT contract: predict_action(...) -> (un-normalized
actions [chunk, 7], hidden), un-normalizing with vla.norm_stats.
"""

from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest
import torch
from safetensors import safe_open

from tvaudit.envs.libero import AGENTVIEW, PROPRIO, WRIST
from tvaudit.errors import TvauditError
from tvaudit.policies.adapters.oft import (
    OFTConfig,
    OFTPolicy,
    center_crop,
    gripper_to_env,
    normalize_proprio,
    prompt,
    remote_class,
)
from tvaudit.policies.client import RemotePolicy
from tvaudit.policies.server import PolicyServer
from tvaudit.weights.layouts import open_checkpoint

CHUNK, SIZE, D = 8, 16, 12
KEY = "libero_goal_no_noops"
Q01 = [-1.0, -2.0, 0.0, -0.5, -0.5, -0.5, 0.0]
Q99 = [1.0, 2.0, 4.0, 0.5, 0.5, 1.5, 1.0]
MASK = [True] * 6 + [False]  # the gripper stays in [0, 1] (as in LIBERO's statistics)
P01, P99 = [-1.0] * 8, [1.0, 1.0, 2.0, 1.0, 1.0, 1.0, 0.05, 0.05]

MODELING = '''
import numpy as np
import torch
from transformers import PretrainedConfig, PreTrainedModel


class TinyOFTConfig(PretrainedConfig):
    model_type = "tiny_oft"

    def __init__(self, hidden_size=12, vocab_size=256, **kwargs):
        self.hidden_size, self.vocab_size = hidden_size, vocab_size
        super().__init__(**kwargs)


class TinyOFT(PreTrainedModel):
    config_class = TinyOFTConfig

    def __init__(self, config):
        super().__init__(config)
        self.llm_dim = config.hidden_size
        self.vision_backbone = torch.nn.Linear(6, config.hidden_size)
        self.language_model = torch.nn.Embedding(config.vocab_size, config.hidden_size)
        self.post_init()

    def predict_action(self, input_ids, attention_mask, pixel_values, unnorm_key, do_sample, proprio,
                       proprio_projector, action_head):
        h = self.vision_backbone(pixel_values.mean(dim=(2, 3))) + self.language_model(input_ids).mean(dim=1)
        h = h + proprio_projector(torch.as_tensor(np.asarray(proprio), dtype=h.dtype)[None])
        a = action_head.predict_action(h).float().numpy()
        stats = self.norm_stats[unnorm_key]["action"]
        low, high, mask = np.array(stats["q01"]), np.array(stats["q99"]), np.array(stats["mask"])
        return np.where(mask, 0.5 * (a + 1) * (high - low + 1e-8) + low, a), h
'''

PROCESSING = '''
import json
import numpy as np
import torch


class TinyProcessor:
    def __init__(self, size):
        self.size, self.texts = size, []

    @classmethod
    def from_pretrained(cls, directory):
        with open(f"{directory}/preprocessor_config.json") as f:
            return cls(json.load(f)["size"])

    def __call__(self, text, image):
        self.texts.append(text)
        pixels = torch.from_numpy(np.asarray(image.resize((self.size, self.size)), np.float32) / 255.0)
        ids = torch.tensor([list(text.encode())[:32]])
        return {"input_ids": ids, "attention_mask": torch.ones_like(ids), "pixel_values": pixels.permute(2, 0, 1)[None]}
'''


class TinyHead(torch.nn.Module):
    """OFT's L1RegressionActionHead constructor; predicts a chunk of normalized actions."""

    def __init__(self, input_dim, hidden_dim, action_dim):
        super().__init__()
        self.fc = torch.nn.Linear(input_dim, CHUNK * action_dim)
        self.action_dim = action_dim

    def predict_action(self, h):
        return torch.tanh(self.fc(h)).reshape(CHUNK, self.action_dim)


class TinyProprio(torch.nn.Module):
    def __init__(self, llm_dim, proprio_dim):
        super().__init__()
        self.fc = torch.nn.Linear(proprio_dim, llm_dim)

    def forward(self, x):
        return self.fc(x)


def build_checkpoint(root, normalized: np.ndarray | None = None):
    """Write the dir; with `normalized` [CHUNK, 7] the head outputs exactly those normalized actions."""
    (root / "modeling_tiny.py").write_text(textwrap.dedent(MODELING))
    (root / "processing_tiny.py").write_text(textwrap.dedent(PROCESSING))
    auto_map = {"AutoConfig": "modeling_tiny.TinyOFTConfig", "AutoModelForVision2Seq": "modeling_tiny.TinyOFT"}
    (root / "config.json").write_text(json.dumps({"model_type": "tiny_oft", "hidden_size": D, "auto_map": auto_map}))
    (root / "preprocessor_config.json").write_text(json.dumps({"size": 8, "auto_map": {"AutoProcessor": "processing_tiny.TinyProcessor"}}))
    model_cls = remote_class(root, "config.json", ["AutoModelForVision2Seq"])
    torch.manual_seed(0)
    model_cls(model_cls.config_class(hidden_size=D)).save_pretrained(root)
    config = json.loads((root / "config.json").read_text())
    (root / "config.json").write_text(json.dumps({**config, "auto_map": auto_map}))  # as OFT checkpoints ship it
    head, proprio = TinyHead(D, D, 7), TinyProprio(D, 8)
    if normalized is not None:
        with torch.no_grad():
            head.fc.weight.zero_()
            head.fc.bias.copy_(torch.atanh(torch.tensor(normalized, dtype=torch.float32)).reshape(-1))
    torch.save({f"module.{k}": v for k, v in head.state_dict().items()}, root / "action_head--2000_checkpoint.pt")
    torch.save({f"module.{k}": v for k, v in proprio.state_dict().items()}, root / "proprio_projector--2000_checkpoint.pt")
    stats = {KEY: {"action": {"q01": Q01, "q99": Q99, "mask": MASK}, "proprio": {"q01": P01, "q99": P99}}}
    (root / "dataset_statistics.json").write_text(json.dumps(stats))
    return root


def load(root, **kw):
    cfg = OFTConfig(image_size=SIZE, device="cpu", dtype="float32", **kw)
    return OFTPolicy.load(root, cfg, action_head_class=TinyHead, proprio_projector_class=TinyProprio)


def libero_obs(b: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {AGENTVIEW: rng.integers(0, 256, (b, SIZE, SIZE, 3), dtype=np.uint8),
            WRIST: rng.integers(0, 256, (b, SIZE, SIZE, 3), dtype=np.uint8),
            PROPRIO: rng.uniform(-1, 1, (b, 8)).astype(np.float32)}


def test_hand_computed_preprocessing():
    assert prompt("Open the Middle Drawer") == "In: What action should the robot take to open the middle drawer?\nOut:"
    assert prompt("Open the Drawer", "qwen") == (
        "<|im_start|>system\nYou are Qwen, created by Alibaba Cloud. You are a helpful assistant.<|im_end|>\n"
        "<|im_start|>user\nWhat action should the robot take to open the drawer?<|im_end|>\n<|im_start|>assistant\n")
    stats = {"q01": [-1.0, 0.0, 0.0], "q99": [3.0, 1.0, 1.0], "mask": [True, True, False]}
    # (1 - -1) * 2 / 4 - 1 = 0;  x = 2 is above q99 = 1 -> clipped to 1;  unmasked 0.3 passes
    np.testing.assert_allclose(normalize_proprio(np.array([1.0, 2.0, 0.3]), stats), [0.0, 1.0, 0.3], atol=1e-7)
    np.testing.assert_array_equal(gripper_to_env(np.array([[0.1, 0.9], [0.1, 0.2]])), [[0.1, -1.0], [0.1, 1.0]])
    flat = np.full((20, 20, 3), 9, np.uint8)
    np.testing.assert_array_equal(center_crop(flat), flat)
    ring = np.zeros((100, 100, 3), np.uint8)
    ring[:2], ring[-2:], ring[:, :2], ring[:, -2:] = 255, 255, 255, 255  # 2 px frame, inside the 2.6 px crop margin
    cropped = center_crop(ring)
    assert cropped.shape == ring.shape and cropped[3:-3, 3:-3].max() == 0 and cropped[0].max() < 255


def test_predict_unnormalizes_and_binarizes_like_the_reference(tmp_path):
    normalized = np.tile(np.array([-1.0, 0.0, 0.5, 0.25, -0.5, 0.9, 0.7]), (CHUNK, 1))
    normalized[::2, 6] = 0.2  # gripper g: 0.7 -> -sign(0.4) = -1 (open); 0.2 -> -sign(-0.6) = +1 (close)
    policy = load(build_checkpoint(tmp_path, normalized))
    got = policy.predict(libero_obs(2), ["open the middle drawer of the cabinet", "put the bowl on the stove"])
    assert got.shape == (2, CHUNK, 7) and got.dtype == np.float32
    # hand: 0.5 (a + 1)(q99 - q01) + q01 for dims 0-5
    first = [-1.0, 0.0, 3.0, 0.125, -0.25, 0.5 * 1.9 * 2.0 - 0.5]
    for row in got:
        np.testing.assert_allclose(row[:, :6], np.tile(first, (CHUNK, 1)), atol=2e-6)
        np.testing.assert_array_equal(row[::2, 6], 1.0)  # g = 0.2 -> sign(-0.6) = -1 -> inverted +1 (close)
        np.testing.assert_array_equal(row[1::2, 6], -1.0)
    texts = policy.processor.texts
    # MergeVLA's Qwen prompt (the default), once for agentview and once for wrist per sample
    assert texts[0] == texts[1] == prompt("open the middle drawer of the cabinet", "qwen")
    assert len(texts) == 4


def test_inputs_reach_the_model_and_weights_are_live_and_checkpoint_keyed(tmp_path):
    root = build_checkpoint(tmp_path)
    policy = load(root)
    obs = libero_obs(3, 1)
    instr = ["a", "b", "c"]
    base = policy.predict(obs, instr)
    moved = dict(obs, **{PROPRIO: obs[PROPRIO][::-1].copy()})
    assert not np.array_equal(policy.predict(moved, instr)[:, :, :6], base[:, :, :6])  # proprio is used
    weights = policy.weights()
    with safe_open(str(root / "model.safetensors"), "pt") as f:
        vlm_keys = set(f.keys())
    assert vlm_keys <= set(weights)
    assert {"action_head.fc.weight", "action_head.fc.bias", "proprio_projector.fc.weight"} <= set(weights)
    assert set(open_checkpoint(root, "mergevla").keys()) <= set(weights)  # the weights layer names the same keys
    saved = weights["action_head.fc.bias"].clone()
    with torch.no_grad():
        weights["action_head.fc.bias"].add_(0.3)
    assert not np.array_equal(policy.predict(obs, instr), base)
    with torch.no_grad():
        weights["action_head.fc.bias"].copy_(saved)
    assert policy.predict(obs, instr).tobytes() == base.tobytes()


def test_served_adapter_declares_libero_inputs(tmp_path):
    policy = load(build_checkpoint(tmp_path))
    with PolicyServer(policy) as server:
        remote = RemotePolicy(server.url, timeout=30)
        assert remote.chunk_size == CHUNK and remote.action_dim == 7
        assert {k: v.shape for k, v in remote.obs_spec.items()} == {
            AGENTVIEW: (SIZE, SIZE, 3), WRIST: (SIZE, SIZE, 3), PROPRIO: (8,)}
        obs = libero_obs(2)
        assert remote.predict(obs, ["x", "y"]).tobytes() == policy.predict(obs, ["x", "y"]).tobytes()


def test_bad_checkpoint_dirs_are_named(tmp_path):
    root = build_checkpoint(tmp_path)
    (root / "proprio_projector--2000_checkpoint.pt").unlink()
    with pytest.raises(TvauditError, match=r"no proprio_projector--\*checkpoint.pt"):
        load(root)
    stats = json.loads((root / "dataset_statistics.json").read_text())
    stats["other"] = stats[KEY]
    (root / "dataset_statistics.json").write_text(json.dumps(stats))
    with pytest.raises(TvauditError, match=r"has statistics for \['libero_goal_no_noops', 'other'\]; pick one"):
        load(root)
    with pytest.raises(TvauditError, match="no statistics for unnorm_key 'nope'"):
        load(root, unnorm_key="nope")
    with pytest.raises(TvauditError, match="prompt style 'llama': choose one of openvla, qwen"):
        load(root, unnorm_key=KEY, prompt="llama")
    (tmp_path / "b").mkdir()
    other = build_checkpoint(tmp_path / "b")
    config = json.loads((other / "config.json").read_text())
    del config["auto_map"]
    (other / "config.json").write_text(json.dumps(config))
    with pytest.raises(TvauditError, match=r"auto_map names none of .* install the MergeVLA / OpenVLA-OFT code"):
        load(other)


def test_openvla_prompt_style(tmp_path):
    policy = load(build_checkpoint(tmp_path), prompt="openvla")
    policy.predict(libero_obs(1), ["Turn on the stove"])
    assert policy.processor.texts == [prompt("turn on the stove")] * 2
