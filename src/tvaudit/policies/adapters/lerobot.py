"""LeRobot pi0 / pi0.5 / SmolVLA policy dirs behind the tvaudit Policy interface, for LIBERO.

Needs `lerobot` (0.4.2 runs on Python 3.10+; `scripts/lerobot_real.py` builds such a venv), imported
only inside LeRobotVLAPolicy.load; nothing else in tvaudit imports this module. What runs without
lerobot (and is tested): reading the dir's config.json, mapping the LIBERO observations to the
policy's input features, building the batch, the per-slot noise, the load checks.

Mapping: the policy's visual input features (config.json `input_features`,
type VISUAL, shape [3, H, W]) are matched to the env's cameras: a key that
names the wrist ("wrist", "image2", "eye_in_hand") gets the wrist image, the
other the agentview; `observation.state` gets the 8-d proprio. Images go in as
float32 CHW in [0, 1] (LeRobot's env-side convention; the LIBERO backend has
already flipped them as LeRobot's LIBERO env processor does), the instruction
as `task`. The policy's own pre/post processors (normalization, tokenization)
run inside, as in `lerobot-eval`.

Noise. These heads are flow matching: `predict` draws each row's initial noise
[chunk_size, max_action_dim] from the generator of the row's slot (seeded by
reset(seeds)) and hands it to the policy's `predict_action_chunk(noise=...)`,
so a row's actions follow its own seed whatever else is in the batch (up to
the float rounding of batched kernels).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, MutableMapping, Sequence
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


def slot_noise(streams: list[torch.Generator], seeds: Sequence[int] | None, slots: Sequence[int],
               shape: tuple[int, ...]) -> torch.Tensor:
    """Initial flow noise [len(slots), *shape]: row r from slot slots[r]'s generator, which is created on
    first use from seeds[slot] (slot s from seed s when reset() got no seeds) and then advances."""
    rows = []
    for slot in slots:
        if seeds is not None and not 0 <= slot < len(seeds):
            raise TvauditError(f"LeRobot policy: slot {slot} was not started by reset() ({len(seeds)} seeds)")
        while len(streams) <= slot:
            k = len(streams)
            streams.append(torch.Generator().manual_seed(int(k if seeds is None else seeds[k])))
        rows.append(torch.randn(shape, generator=streams[slot], dtype=torch.float32))
    return torch.stack(rows)


def fill_from_checkpoint(live: Mapping[str, torch.Tensor], source: Any, directory: str | Path) -> list[str]:
    """Copy every tensor of model.safetensors into the policy (same key, dtype and shape, else an error), then
    prove the result: each equals the file bit for bit and every other live tensor shares storage with one
    of them (tied weights are saved once: lerobot 0.4.2 saves pi0.5's embed_tokens / lm_head pair as
    lm_head only). The policy was built without its random init, so an unfilled tensor is an error, not
    a silent random weight (lerobot's pi0 / pi0.5 from_pretrained catches a failed load and goes on).
    Returns the file's keys: the names edits address."""
    keys = list(source.keys())
    missing = [k for k in keys if k not in live]
    if missing:
        raise TvauditError(f"{directory}: the policy has no parameters {missing[:3]} that model.safetensors holds")
    with torch.no_grad():
        for k in keys:
            t, info = live[k], source.info(k)
            if info.dtype != t.dtype or tuple(info.shape) != tuple(t.shape):
                raise TvauditError(f"{directory}: {k} is {tuple(info.shape)} {info.dtype} in model.safetensors, "
                                   f"{tuple(t.shape)} {t.dtype} in the policy built from its config.json")
            t.copy_(source.get(k))
    filled = set()
    for k in keys:  # a second pass: two file keys on one storage would have overwritten each other
        t = live[k].detach()
        if not torch.equal(source.get(k).to(t.device), t):
            raise TvauditError(f"{directory}: {k} does not hold its model.safetensors value after loading "
                               "(two saved tensors share its storage in the policy)")
        filled.add(t.untyped_storage().data_ptr())
    stray = [k for k, t in live.items() if k not in source and t.untyped_storage().data_ptr() not in filled]
    if stray:
        raise TvauditError(f"{directory}: the policy has {len(stray)} tensors model.safetensors lacks, e.g. {stray[:3]}")
    return keys


def tie_transformers_weights(policy: Any) -> None:
    """Tie the weights of the transformers models inside a policy (what their post_init does after the
    random init that no_init_weights skips; transformers' own from_pretrained ties them afterwards too)."""
    for module in policy.modules():
        if hasattr(module, "_tied_weights_keys") and callable(getattr(module, "get_input_embeddings", None)):
            if module.get_input_embeddings() is not None:  # pi0.5 drops its action expert's token embedding
                module.tie_weights()


class LeRobotVLAPolicy(EditablePolicy):
    action_dim = 7
    stochastic = True  # flow matching: actions follow the sampled initial noise

    def __init__(self, policy: Any, preprocessor: Any, postprocessor: Any, config: dict, keys: Sequence[str]):
        self.policy, self.preprocessor, self.postprocessor = policy, preprocessor, postprocessor
        self.config = config
        self.chunk_size = int(config.get("n_action_steps") or config.get("chunk_size") or 1)
        self.obs_spec = obs_spec(config)
        self.keys = list(keys)
        self.noise_shape = (int(policy.config.chunk_size), int(policy.config.max_action_dim))
        self._seeds: list[int] | None = None
        self._streams: list[torch.Generator] = []

    @classmethod
    def load(cls, directory: str | Path, device: str | None = None) -> LeRobotVLAPolicy:
        config = read_config(directory)
        try:
            from lerobot.configs.policies import PreTrainedConfig
            from lerobot.policies.factory import get_policy_class, make_pre_post_processors
            from transformers.modeling_utils import no_init_weights  # lerobot's VLAs are transformers models
        except ImportError as e:
            raise TvauditError(
                f"LeRobot policies need the `lerobot` package ({e}): run `tvaudit serve --policy lerobot` "
                "from a venv with lerobot installed (scripts/lerobot_real.py setup builds one with lerobot 0.4.2)"
            ) from e
        from tvaudit.weights import open_checkpoint

        policy_config = PreTrainedConfig.from_pretrained(str(directory))
        if device is not None:
            policy_config.device = device  # the policy is built there; the saved config names the training device
        # Skip the random init that the file replaces, as transformers' own from_pretrained does (pi0.5 draws
        # it in float32 and only then casts to bfloat16: 14 GiB at its 3.6 B parameters); then tie, and fill
        # every tensor from the file whatever lerobot's loader did, and prove it.
        with no_init_weights():
            policy = get_policy_class(config["type"]).from_pretrained(str(directory), config=policy_config)
        tie_transformers_weights(policy)
        policy.eval()
        for p in policy.parameters():
            p.requires_grad_(False)
        keys = fill_from_checkpoint(policy.state_dict(keep_vars=True), open_checkpoint(directory, layout="lerobot"),
                                    directory)
        pre, post = make_pre_post_processors(
            policy.config, pretrained_path=str(directory),
            preprocessor_overrides={"device_processor": {"device": str(policy.config.device)}})
        return cls(policy, pre, post, config, keys)

    def reset(self, seeds: Sequence[int] | None = None) -> None:
        self.policy.reset()
        self._seeds = None if seeds is None else [int(s) for s in seeds]
        self._streams = []

    def weights(self) -> MutableMapping[str, torch.Tensor]:
        live = self.policy.state_dict(keep_vars=True)
        return {k: live[k] for k in self.keys}  # one key per tensor, as saved: a tied weight is edited once

    @torch.inference_mode()
    def predict(self, obs: dict[str, np.ndarray], instructions: Sequence[str],
                slots: Sequence[int] | None = None) -> np.ndarray:
        rows = list(range(len(instructions))) if slots is None else [int(s) for s in slots]
        if len(rows) != len(instructions):
            raise TvauditError(f"LeRobot policy: {len(rows)} slots for {len(instructions)} rows")
        noise = slot_noise(self._streams, self._seeds, rows, self.noise_shape)
        batch = self.preprocessor(to_batch(obs, instructions, self.config))
        device = next(iter(self.policy.parameters())).device
        chunk = self.policy.predict_action_chunk(batch, noise=noise.to(device))
        actions = self.postprocessor(chunk)[:, : self.chunk_size].float().cpu().numpy()
        if actions.shape != (len(instructions), self.chunk_size, self.action_dim):
            raise TvauditError(f"LeRobot policy returned actions {actions.shape}, expected "
                               f"[{len(instructions)}, {self.chunk_size}, {self.action_dim}]")
        return actions
