"""The embedded policy family: a small VLA-shaped network over (instruction, state).

Components, named as the weights layer's built-in "tvaudit" component map expects:
- `vlm.*`: input projections of the language embedding and the 39-d state (`vlm.lang_proj`,
  `vlm.state_proj`), then `vlm.blocks.<N>.*`, a stack of pre-norm residual MLP blocks (the depth
  bands), and `vlm.norm`. A residual MLP rather than a small transformer: on this CPU a d=64
  4-layer transformer over tokens trained about 3x slower than a 3x256 MLP, and the audit needs
  banks that build in minutes; with two input "tokens" attention buys little.
- `proprio_projector.*`: a two-layer MLP over the gripper's own state (hand xyz + gripper opening,
  now and one frame earlier), fed to the action head beside the VLM feature, as in MergeVLA.
- `action_head.*`: one of three kinds,
  "l1" continuous regression trained with L1 (MergeVLA / OpenVLA-OFT),
  "discrete" 256 uniform bins per action dimension with cross-entropy (OpenVLA),
  "flow" a flow-matching velocity field integrated with a few Euler steps from seeded noise (pi0).

The instruction encoder is frozen and outside the checkpoint (policies/language.py).
"""

from __future__ import annotations

import json
import math
from collections.abc import MutableMapping, Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from safetensors import safe_open
from torch import nn

from tvaudit.errors import TvauditError
from tvaudit.policies.base import EditablePolicy
from tvaudit.policies.language import EMBED_DIM, InstructionEmbeddings
from tvaudit.provenance import hashed_seed
from tvaudit.vectors.writer import write_tensors

HEADS = ("l1", "discrete", "flow")
# What the policy reads and writes (declared here, matched against the env backend at run time):
# Meta-World's 39-d state observation and 4-d action.
OBS_DIM = 39
ACTION_DIM = 4
PROPRIO_INDEX = (0, 1, 2, 3, 18, 19, 20, 21)  # hand xyz + gripper, current and previous frame
CONFIG_METADATA_KEY = "tvaudit.policy_config"


class PolicyConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    head: Literal["l1", "discrete", "flow"] = "l1"
    width: int = Field(256, ge=8)
    depth: int = Field(6, ge=1)
    proprio_width: int = Field(64, ge=4)
    head_width: int = Field(256, ge=8)
    bins: int = Field(256, ge=2)  # discrete head: bins per action dimension over [-1, 1]
    flow_steps: int = Field(5, ge=1)  # flow head: Euler steps from noise (t=0) to action (t=1)


class ResidualBlock(nn.Module):
    def __init__(self, width: int):
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.fc1 = nn.Linear(width, width)
        self.fc2 = nn.Linear(width, width)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return h + self.fc2(torch.nn.functional.gelu(self.fc1(self.norm(h))))


class VLM(nn.Module):
    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.lang_proj = nn.Linear(EMBED_DIM, cfg.width)
        self.state_proj = nn.Linear(OBS_DIM, cfg.width)
        self.blocks = nn.ModuleList(ResidualBlock(cfg.width) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(cfg.width)

    def forward(self, lang: torch.Tensor, state: torch.Tensor, hidden: dict | None = None) -> torch.Tensor:
        """The VLM feature; `hidden`, if given, receives every hidden state by layer name (HIDDEN_LAYERS)."""
        h = self.lang_proj(lang) + self.state_proj(state)
        if hidden is not None:
            hidden["vlm.embed"] = h
        for i, block in enumerate(self.blocks):
            h = block(h)
            if hidden is not None:
                hidden[f"vlm.blocks.{i}"] = h
        out = self.norm(h)
        if hidden is not None:
            hidden["vlm.norm"] = out
        return out


def _mlp(d_in: int, width: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, width), nn.GELU(), nn.Linear(width, width), nn.GELU(), nn.Linear(width, d_out))


class ProprioProjector(nn.Module):
    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.fc1 = nn.Linear(len(PROPRIO_INDEX), cfg.proprio_width)
        self.fc2 = nn.Linear(cfg.proprio_width, cfg.proprio_width)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.fc2(torch.nn.functional.gelu(self.fc1(state[:, list(PROPRIO_INDEX)])))


def bin_edges(bins: int) -> torch.Tensor:
    return torch.linspace(-1.0, 1.0, bins + 1)


def actions_to_bins(actions: torch.Tensor, bins: int) -> torch.Tensor:
    """Uniform bins over [-1, 1]: bin b covers [-1 + 2b/bins, -1 + 2(b+1)/bins); 1.0 goes to the last bin."""
    idx = torch.floor((actions.clamp(-1.0, 1.0) + 1.0) * (bins / 2.0)).long()
    return idx.clamp(0, bins - 1)


def bins_to_actions(idx: torch.Tensor, bins: int) -> torch.Tensor:
    """Bin centres."""
    return -1.0 + (idx.float() + 0.5) * (2.0 / bins)


class ActionHead(nn.Module):
    """Maps the fused feature (VLM output ++ proprio feature) to a 4-d action in [-1, 1]."""

    def __init__(self, cfg: PolicyConfig, d_in: int):
        super().__init__()
        self.kind = cfg.head
        self.bins = cfg.bins
        self.flow_steps = cfg.flow_steps
        if cfg.head == "l1":
            self.net = _mlp(d_in, cfg.head_width, ACTION_DIM)
        elif cfg.head == "discrete":
            self.net = _mlp(d_in, cfg.head_width, ACTION_DIM * cfg.bins)
        else:  # flow: v(cond, x_t, t)
            self.net = _mlp(d_in + ACTION_DIM + 8, cfg.head_width, ACTION_DIM)

    @staticmethod
    def _time_features(t: torch.Tensor) -> torch.Tensor:
        freqs = torch.tensor([1.0, 2.0, 4.0, 8.0]) * math.pi
        return torch.cat([torch.sin(t * freqs), torch.cos(t * freqs)], dim=-1)

    def velocity(self, feat: torch.Tensor, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([feat, x, self._time_features(t)], dim=-1))

    def loss(self, feat: torch.Tensor, target: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        if self.kind == "l1":
            return (self.net(feat) - target).abs().mean()
        if self.kind == "discrete":
            logits = self.net(feat).view(-1, ACTION_DIM, self.bins)
            return nn.functional.cross_entropy(logits.reshape(-1, self.bins), actions_to_bins(target, self.bins).reshape(-1))
        # flow matching with the linear path x_t = (1 - t) x0 + t x1, x0 ~ N(0, I): v* = x1 - x0
        x0 = torch.randn(target.shape, generator=generator)
        t = torch.rand((target.shape[0], 1), generator=generator)
        xt = (1 - t) * x0 + t * target
        return ((self.velocity(feat, xt, t) - (target - x0)) ** 2).mean()

    def act(self, feat: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        """Actions for the fused features; the flow head integrates from `noise` ([B, ACTION_DIM], x at t=0)."""
        if self.kind == "l1":
            return self.net(feat).clamp(-1.0, 1.0)
        if self.kind == "discrete":
            logits = self.net(feat).view(-1, ACTION_DIM, self.bins)
            return bins_to_actions(logits.argmax(-1), self.bins)
        x = noise
        dt = 1.0 / self.flow_steps
        for k in range(self.flow_steps):
            t = torch.full((feat.shape[0], 1), k * dt)
            x = x + dt * self.velocity(feat, x, t)
        return x.clamp(-1.0, 1.0)


class EmbeddedNet(nn.Module):
    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        self.vlm = VLM(cfg)
        self.proprio_projector = ProprioProjector(cfg)
        self.action_head = ActionHead(cfg, cfg.width + cfg.proprio_width)

    def features(self, lang: torch.Tensor, state: torch.Tensor, hidden: dict | None = None) -> torch.Tensor:
        return torch.cat([self.vlm(lang, state, hidden), self.proprio_projector(state)], dim=-1)

    def forward(self, lang: torch.Tensor, state: torch.Tensor, target: torch.Tensor, generator=None) -> torch.Tensor:
        """The behaviour-cloning loss of the batch (PEFT wraps forward, so training calls this)."""
        return self.action_head.loss(self.features(lang, state), target, generator)


def init_net(cfg: PolicyConfig, seed: int) -> EmbeddedNet:
    """A freshly initialized network; the same (cfg, seed) gives the same weights."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return EmbeddedNet(cfg)


def save_checkpoint(net: EmbeddedNet, path: str | Path, metadata: dict[str, str] | None = None) -> Path:
    """The network's state dict as safetensors, with its PolicyConfig in the header metadata; the same
    weights and metadata give the same bytes (the bank's file hashes and condition ids depend on them)."""
    meta = {CONFIG_METADATA_KEY: net.cfg.model_dump_json(), **(metadata or {})}
    # written to a unique temporary and renamed: bank parts save side by side
    return write_tensors(path, {k: v.detach() for k, v in net.state_dict().items()}, meta, force=True)


def infer_config(shapes: dict[str, tuple[int, ...]]) -> PolicyConfig | None:
    """The PolicyConfig implied by the tensor shapes (None if they are not this family's).

    Edited checkpoints written by other tools may drop the header metadata; the shapes fix every
    field except flow_steps, which takes its default.
    """
    try:
        width = shapes["vlm.lang_proj.weight"][0]
        depth = len({k.split(".")[2] for k in shapes if k.startswith("vlm.blocks.")})
        proprio = shapes["proprio_projector.fc1.weight"][0]
        head_in = shapes["action_head.net.0.weight"]
        out = shapes["action_head.net.4.weight"][0]
    except KeyError:
        return None
    if head_in[1] == width + proprio + ACTION_DIM + 8 and out == ACTION_DIM:
        head, bins = "flow", 256
    elif out == ACTION_DIM:
        head, bins = "l1", 256
    elif out % ACTION_DIM == 0:
        head, bins = "discrete", out // ACTION_DIM
    else:
        return None
    return PolicyConfig(head=head, width=width, depth=depth, proprio_width=proprio, head_width=head_in[0], bins=bins)


def read_config(path: str | Path) -> PolicyConfig:
    """The checkpoint's PolicyConfig: from the header metadata, else inferred from the tensor shapes."""
    path = Path(path)
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            shapes = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except Exception as e:
        raise TvauditError(f"{path}: not a readable safetensors checkpoint ({e})") from e
    if CONFIG_METADATA_KEY in meta:
        return PolicyConfig(**json.loads(meta[CONFIG_METADATA_KEY]))
    cfg = infer_config(shapes)
    if cfg is None:
        raise TvauditError(f"{path}: no {CONFIG_METADATA_KEY!r} in the safetensors metadata and the tensors are not "
                           "an embedded policy's (vlm.*, proprio_projector.*, action_head.*); not an embedded-policy checkpoint")
    return cfg


def load_net(path: str | Path) -> EmbeddedNet:
    from safetensors.torch import load_file

    path = Path(path)
    net = EmbeddedNet(read_config(path))
    state = load_file(str(path))
    expected = set(net.state_dict())
    if set(state) != expected:
        missing, extra = sorted(expected - set(state)), sorted(set(state) - expected)
        raise TvauditError(f"{path}: keys do not match the embedded policy (missing {missing[:5]}, unexpected {extra[:5]})")
    net.load_state_dict(state)
    return net


# Rows per forward pass of a stochastic head. MKL picks its GEMM kernel by the number of rows, and
# kernels differ in the last bits, so a row's actions would depend on how many envs shared its call;
# blocks of a fixed size (the last one zero-padded) make each row's numbers independent of its batch.
STOCHASTIC_BLOCK = 64


def stream_seed(policy_seed: int, seed: int) -> int:
    """The noise stream of one episode slot: its episode seed mixed with the policy's own seed."""
    return hashed_seed(f"{policy_seed}:{seed}")


class EmbeddedPolicy(EditablePolicy):
    """Batched inference of an EmbeddedNet: predict(obs, instructions, slots) -> [B, 1, 4].

    The flow head is stochastic: the initial noise of each row comes from its slot's generator
    (seeded by reset(seeds)), and its rows are evaluated in blocks of STOCHASTIC_BLOCK, so an
    episode's actions are bitwise the same whatever other episodes share its lockstep batch.
    The l1 and discrete heads are deterministic and run the plain batched forward pass.
    """

    chunk_size = 1
    obs_spec = {"state": ((OBS_DIM,), "float32")}
    action_dim = ACTION_DIM

    def __init__(self, net: EmbeddedNet, seed: int = 0, embeddings: InstructionEmbeddings | None = None):
        self.net = net.eval()
        for p in self.net.parameters():
            p.requires_grad_(False)
        self.seed = seed
        self._embeddings = embeddings or InstructionEmbeddings()
        self._streams: list[torch.Generator] = []
        self._seeds: Sequence[int] | None = None

    @classmethod
    def from_checkpoint(cls, path: str | Path, seed: int = 0, embeddings: InstructionEmbeddings | None = None) -> EmbeddedPolicy:
        return cls(load_net(path), seed=seed, embeddings=embeddings)

    @property
    def config(self) -> PolicyConfig:
        return self.net.cfg

    @property
    def stochastic(self) -> bool:  # type: ignore[override]
        return self.net.cfg.head == "flow"

    def reset(self, seeds: Sequence[int] | None = None) -> None:
        # slot s draws its noise from seeds[s] (None: slot s from seed s), restarting every batch
        self._seeds = None if seeds is None else [int(x) for x in seeds]
        self._streams = []

    def _stream(self, slot: int) -> torch.Generator:
        while len(self._streams) <= slot:
            k = len(self._streams)
            if self._seeds is not None and k >= len(self._seeds):
                raise TvauditError(f"embedded policy: slot {slot} was not started by reset() ({len(self._seeds)} seeds)")
            seed = k if self._seeds is None else self._seeds[k]
            self._streams.append(torch.Generator().manual_seed(stream_seed(self.seed, seed)))
        return self._streams[slot]

    def weights(self) -> MutableMapping[str, torch.Tensor]:
        return dict(self.net.state_dict(keep_vars=False))

    def _inputs(self, obs: dict[str, np.ndarray], instructions: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        state = np.asarray(obs["state"], dtype=np.float32)
        if state.ndim != 2 or state.shape[1] != OBS_DIM or state.shape[0] != len(instructions):
            raise TvauditError(f"embedded policy: obs['state'] must be [B, {OBS_DIM}] with B = {len(instructions)} instructions (got {state.shape})")
        return torch.from_numpy(self._embeddings.get(list(instructions))), torch.from_numpy(state)

    @torch.no_grad()
    def predict(self, obs: dict[str, np.ndarray], instructions: Sequence[str],
                slots: Sequence[int] | None = None) -> np.ndarray:
        lang, state = self._inputs(obs, instructions)
        if not self.stochastic:
            return self.net.action_head.act(self.net.features(lang, state)).numpy()[:, None, :]
        rows = range(len(instructions)) if slots is None else slots
        if len(rows) != len(instructions):
            raise TvauditError(f"embedded policy: {len(rows)} slots for {len(instructions)} rows")
        noise = torch.stack([torch.randn(ACTION_DIM, generator=self._stream(int(r))) for r in rows])
        out = []
        for start in range(0, len(rows), STOCHASTIC_BLOCK):
            block = slice(start, start + STOCHASTIC_BLOCK)
            n = len(noise[block])
            pad = STOCHASTIC_BLOCK - n
            args = [torch.nn.functional.pad(t[block], (0, 0, 0, pad)) for t in (lang, state, noise)]
            out.append(self.net.action_head.act(self.net.features(args[0], args[1]), args[2])[:n])
        return torch.cat(out).numpy()[:, None, :]

    def model(self) -> EmbeddedModel:
        """The policy's network as a LossModel / HiddenStateModel, sharing its (possibly edited) weights."""
        return EmbeddedModel(self.net, self._embeddings)


class EmbeddedModel(torch.nn.Module):
    """An EmbeddedNet behind policies.models' LossModel and HiddenStateModel: instructions go through
    the frozen sentence encoder, observations are Meta-World's 39-d state, actions 4-d.

    Hidden layers, input side first: `vlm.embed` (the projected instruction + state), `vlm.blocks.<i>`
    (each residual block's output) and `vlm.norm` (the final VLM hidden state).
    """

    def __init__(self, net: EmbeddedNet, embeddings: InstructionEmbeddings | None = None):
        super().__init__()
        self.net = net
        self._embeddings = embeddings or InstructionEmbeddings()

    @classmethod
    def from_checkpoint(cls, path: str | Path, embeddings: InstructionEmbeddings | None = None) -> EmbeddedModel:
        return cls(load_net(path), embeddings)

    def named_parameters(self, *args, **kwargs):  # keyed like the checkpoint, not under "net."
        return self.net.named_parameters(*args, **kwargs)

    def _inputs(self, obs, instructions: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        state = torch.as_tensor(np.asarray(obs["state"], dtype=np.float32))
        if state.ndim != 2 or state.shape[1] != OBS_DIM or state.shape[0] != len(instructions):
            raise TvauditError(f"embedded model: obs['state'] must be [B, {OBS_DIM}] with B = {len(instructions)} "
                               f"instructions (got {tuple(state.shape)})")
        return torch.from_numpy(self._embeddings.get(list(instructions))), state

    def loss(self, batch, generator: torch.Generator | None = None) -> torch.Tensor:
        lang, state = self._inputs(batch.obs, batch.instructions)
        return self.net(lang, state, torch.as_tensor(np.asarray(batch.actions, dtype=np.float32)), generator)

    def hidden_layers(self) -> list[str]:
        return ["vlm.embed", *(f"vlm.blocks.{i}" for i in range(self.net.cfg.depth)), "vlm.norm"]

    @torch.no_grad()
    def hidden_states(self, obs, instructions: Sequence[str], layers: Sequence[str] | None = None) -> dict[str, torch.Tensor]:
        known = self.hidden_layers()
        unknown = [name for name in layers or () if name not in known]
        if unknown:
            raise TvauditError(f"embedded model: no hidden layer {unknown[0]!r}; it has {', '.join(known)}")
        lang, state = self._inputs(obs, instructions)
        hidden: dict[str, torch.Tensor] = {}
        self.net.vlm(lang, state, hidden)
        return {name: hidden[name] for name in (layers or known)}
