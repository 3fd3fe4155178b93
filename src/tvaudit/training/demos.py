"""Demonstrations from Meta-World's scripted experts, cached on disk with a manifest.

Each episode starts at an init index from DEMO_INDEX_START up (disjoint from the selection and
held-out splits 0-39), executes the expert's action plus Gaussian noise (sigma about 0.3) and is
kept only if it succeeds. The recorded label is the expert's clean action at each visited state
(noise widens the visited states; the clean label keeps the target sharp). Everything is
deterministic for (skill, seed): the noise of episode k comes from numpy's generator seeded with
(seed, init index).

The cache holds one safetensors file per (skill, settings) and a manifest next to it with the
settings, counts and the file's sha256; a file whose hash does not match is rebuilt.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file, save_file

from tvaudit.envs.base import Suite
from tvaudit.envs.metaworld import OBS_DIM, MetaWorldBackend
from tvaudit.envs.metaworld_expert import scripted_expert
from tvaudit.errors import TvauditError
from tvaudit.files import atomic_path, write_json
from tvaudit.paths import cache_dir
from tvaudit.policies.base import Policy
from tvaudit.provenance import file_sha256, json_sha256

DEMO_INDEX_START = 1000
FORMAT_VERSION = 2  # 2: reach experts aim the TCP (envs.metaworld.TCP_AIMED)


@dataclass(frozen=True)
class Demos:
    skill: str
    state: np.ndarray  # [N, 39] float32, visited states
    action: np.ndarray  # [N, 4] float32, the expert's clean action there
    episodes: int  # successful episodes kept
    attempts: int  # episodes tried
    sha256: str  # of the cached file


def expert_action(expert, obs: np.ndarray) -> np.ndarray:
    """The scripted expert's action at `obs` (float64), clipped to the action box."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "Constant(s) may be too high": the env clips, and so do we
        return np.clip(expert.get_action(obs), -1.0, 1.0)


class ScriptedExpertPolicy(Policy):
    """The scripted experts behind the Policy interface, each env's expert chosen by its instruction:
    the closed-loop throughput reference of the embedded policy (benchmarks/bench_bank.py)."""

    def __init__(self, suite: Suite):
        self._skill_of = {text: s.name for s in suite.skills for text in (s.instruction, *s.paraphrases)}
        self._experts = {s.name: scripted_expert(s.name) for s in suite.skills}

    def predict(self, obs: dict[str, np.ndarray], instructions: Sequence[str],
                slots: Sequence[int] | None = None) -> np.ndarray:
        states = np.asarray(obs["state"], dtype=np.float64)
        out = np.empty((len(instructions), 1, 4), dtype=np.float32)
        for row, text in enumerate(instructions):
            skill = self._skill_of.get(text)
            if skill is None:
                raise TvauditError(f"scripted expert: no skill has the instruction {text!r}")
            out[row, 0] = expert_action(self._experts[skill], states[row, :OBS_DIM])
        return out


def run_noisy_expert(backend: MetaWorldBackend, suite: str, skill: str, init_index: int, sigma: float, seed: int,
                     max_steps: int) -> tuple[np.ndarray, np.ndarray, bool]:
    """One episode: (states [T, 39], clean expert actions [T, 4], success)."""
    expert = scripted_expert(skill)
    rng = np.random.default_rng([seed, init_index])
    env = backend.make_env(suite, skill, init_index)
    states, actions = [], []
    success = False
    try:
        env.reset()
        for _ in range(max_steps):
            obs = env.observe()["state"]
            a = expert_action(expert, obs.astype(np.float64))
            states.append(obs)
            actions.append(a.astype(np.float32))
            if env.step(np.clip(a + sigma * rng.standard_normal(4), -1.0, 1.0)):
                success = True
                break
    finally:
        env.close()
    return np.asarray(states, np.float32).reshape(-1, 39), np.asarray(actions, np.float32).reshape(-1, 4), success


def _settings(suite: str, skill: str, episodes: int, sigma: float, seed: int, max_steps: int) -> dict:
    return {"format": FORMAT_VERSION, "suite": suite, "skill": skill, "episodes": episodes, "sigma": sigma, "seed": seed,
            "max_steps": max_steps, "index_start": DEMO_INDEX_START}


def demo_path(root: Path, settings: dict) -> Path:
    key = json_sha256(settings)[:16]
    return root / f"{settings['skill']}-{key}.safetensors"


def _load_cached(path: Path, settings: dict) -> Demos | None:
    manifest = path.with_suffix(".manifest.json")
    try:
        meta = json.loads(manifest.read_text())
    except (OSError, ValueError):
        return None
    if meta.get("settings") != settings or not path.is_file() or file_sha256(path) != meta.get("sha256"):
        return None  # stale or corrupt: rebuild, never trust it
    arrays = load_file(str(path))
    return Demos(settings["skill"], arrays["state"], arrays["action"], meta["kept"], meta["attempts"], meta["sha256"])


def load_demos(backend: MetaWorldBackend, suite: str, skill: str, episodes: int, sigma: float = 0.3, seed: int = 0,
               max_steps: int | None = None, root: Path | None = None) -> Demos:
    """`episodes` successful noisy-expert episodes of `skill` (cached; built on first use)."""
    backend.skill(suite, skill)
    max_steps = max_steps or backend.suite(suite).max_steps
    settings = _settings(suite, skill, episodes, sigma, seed, max_steps)
    root = Path(root) if root is not None else cache_dir() / "demos"
    path = demo_path(root, settings)
    cached = _load_cached(path, settings)
    if cached is not None:
        return cached
    states, actions = [], []
    kept = attempts = 0
    max_attempts = 4 * episodes  # some experts fail under noise; stop rather than loop forever
    while kept < episodes and attempts < max_attempts:
        s, a, ok = run_noisy_expert(backend, suite, skill, DEMO_INDEX_START + attempts, sigma, seed, max_steps)
        attempts += 1
        if ok:
            states.append(s)
            actions.append(a)
            kept += 1
    if kept == 0:
        raise TvauditError(f"demos: the scripted expert of {skill!r} succeeded in none of {attempts} noisy episodes "
                           f"(sigma {sigma}); lower the noise or leave the skill out")
    try:
        root.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            save_file({"state": np.concatenate(states), "action": np.concatenate(actions)}, str(tmp))
            digest = file_sha256(tmp)  # of the bytes written, before they become visible under `path`
        write_json(path.with_suffix(".manifest.json"), {"settings": settings, "kept": kept, "attempts": attempts,
                                                        "samples": int(sum(len(s) for s in states)), "sha256": digest})
    except OSError as e:
        raise TvauditError(f"demos: cannot write the demo cache under {root} ({e}); set TVAUDIT_CACHE to a writable directory") from e
    return Demos(skill, np.concatenate(states), np.concatenate(actions), kept, attempts, digest)
