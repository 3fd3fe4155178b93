"""LeRobot pi0.5 / SmolVLA policy dirs behind the tvaudit Policy interface, for LIBERO.

Needs `lerobot` (0.6 requires Python >= 3.12), imported only inside
LeRobotVLAPolicy.load; nothing else in tvaudit imports this module. What runs
without lerobot (and is tested): reading the dir's config.json, mapping the
LIBERO observations to the policy's input features, building the batch.

Mapping: the policy's visual input features (config.json `input_features`,
type VISUAL, shape [3, H, W]) are matched to the env's cameras: a key that
names the wrist ("wrist", "image2", "eye_in_hand") gets the wrist image, the
other the agentview; `observation.state` gets the 8-d proprio. Images go in as
float32 CHW in [0, 1] (LeRobot's env-side convention), the instruction as
`task`. The policy's own pre/post processors (normalization, tokenization)
run inside, as in `lerobot-eval`.
"""

from __future__ import annotations

import json
from collections.abc import MutableMapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tvaudit.errors import TvauditError
from tvaudit.observations import AGENTVIEW, PROPRIO, PROPRIO_DIM, WRIST
from tvaudit.policies.base import EditablePolicy

STATE_KEY = "observation.state"
SUPPORTED = ("pi05", "smolvla", "pi0")
_WRIST_HINTS = ("wrist", "image2", "eye_in_hand")


def read_config(directory: str | Path) -> dict:
    path = Path(directory) / "config.json"
    try:
        config = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise TvauditError(f"{path}: cannot read the LeRobot policy config ({e})") from e
    if config.get("type") not in SUPPORTED:
        raise TvauditError(f"{path}: policy type {config.get('type')!r} is not one of {list(SUPPORTED)}")
    if not isinstance(config.get("input_features"), dict):
        raise TvauditError(f"{path}: no `input_features`; is this a LeRobot policy dir (config.json + model.safetensors)?")
    return config


def camera_map(config: dict) -> dict[str, str]:
    """{policy image key: env camera key (agentview / wrist)}."""
    visual = [k for k, f in config["input_features"].items() if f.get("type") == "VISUAL"]
    wrist = [k for k in visual if any(h in k.lower() for h in _WRIST_HINTS)]
    other = [k for k in visual if k not in wrist]
    if len(other) > 1 or len(wrist) > 1 or not visual:
        raise TvauditError(
            f"cannot match the policy's image inputs {visual} to LIBERO's agentview + wrist cameras; "
            f"expected one agentview key and at most one key naming {list(_WRIST_HINTS)}"
        )
    return {**{k: AGENTVIEW for k in other}, **{k: WRIST for k in wrist}}


def obs_spec(config: dict) -> dict[str, tuple[tuple[int, ...], str]]:
    """The LIBERO observations this policy reads, with the image sizes its config declares."""
    features = config["input_features"]
    spec: dict[str, tuple[tuple[int, ...], str]] = {}
    for key, camera in camera_map(config).items():
        c, h, w = features[key]["shape"]
        if c != 3:
            raise TvauditError(f"input feature {key} has {c} channels; LIBERO cameras give RGB")
        spec[camera] = ((h, w, 3), "uint8")
    if STATE_KEY in features:
        dim = features[STATE_KEY]["shape"][0]
        if dim != PROPRIO_DIM:
            raise TvauditError(f"{STATE_KEY} is {dim}-d in the policy config; LIBERO's proprio is {PROPRIO_DIM}-d")
        spec[PROPRIO] = ((PROPRIO_DIM,), "float32")
    return spec


def to_batch(obs: dict[str, np.ndarray], instructions: Sequence[str], config: dict) -> dict[str, Any]:
    """LIBERO observations [B, ...] -> LeRobot's raw batch (before the policy's preprocessor)."""
    batch: dict[str, Any] = {}
    for key, camera in camera_map(config).items():
        images = torch.from_numpy(np.ascontiguousarray(obs[camera]))
        batch[key] = images.permute(0, 3, 1, 2).float() / 255.0
    if STATE_KEY in config["input_features"]:
        batch[STATE_KEY] = torch.from_numpy(np.asarray(obs[PROPRIO], np.float32))
    batch["task"] = list(instructions)
    return batch


class LeRobotVLAPolicy(EditablePolicy):
    action_dim = 7

    def __init__(self, policy: Any, preprocessor: Any, postprocessor: Any, config: dict):
        self.policy, self.preprocessor, self.postprocessor = policy, preprocessor, postprocessor
        self.config = config
        self.chunk_size = int(config.get("n_action_steps") or config.get("chunk_size") or 1)
        self.obs_spec = obs_spec(config)

    @classmethod
    def load(cls, directory: str | Path, device: str | None = None) -> LeRobotVLAPolicy:
        config = read_config(directory)
        try:
            from lerobot.policies.factory import get_policy_class, make_pre_post_processors
        except ImportError as e:
            raise TvauditError(
                f"LeRobot policies need the `lerobot` package ({e}); lerobot 0.6 needs Python >= 3.12: "
                "run `tvaudit serve --policy lerobot` from a Python 3.12 venv with lerobot installed"
            ) from e
        policy = get_policy_class(config["type"]).from_pretrained(str(directory))
        if device is not None:
            policy.to(device)
        policy.eval()
        for p in policy.parameters():
            p.requires_grad_(False)
        pre, post = make_pre_post_processors(policy.config, pretrained_path=str(directory))
        return cls(policy, pre, post, config)

    def reset(self) -> None:
        self.policy.reset()

    def weights(self) -> MutableMapping[str, torch.Tensor]:
        return dict(self.policy.state_dict(keep_vars=True))

    @torch.inference_mode()
    def predict(self, obs: dict[str, np.ndarray], instructions: Sequence[str]) -> np.ndarray:
        batch = self.preprocessor(to_batch(obs, instructions, self.config))
        actions = self.postprocessor(self.policy.predict_action_chunk(batch))
        actions = actions[:, : self.chunk_size].float().cpu().numpy()
        if actions.shape[0] != len(instructions) or actions.shape[2] != self.action_dim:
            raise TvauditError(f"LeRobot policy returned actions {actions.shape}, expected [B, chunk, {self.action_dim}]")
        return actions
