"""A small real closed-loop test world: a 1-D point mass and a tiny torch policy.

Skill s_k asks the mass to reach goal g = +-(0.3 + 0.1 k) from x = 0 (the sign
and a small offset depend on the init index). The policy moves at velocity
gain[k] * tanh(4 (g - x)); an episode succeeds when |x - g| < 0.02 within
max_steps. Subtracting alpha * tau_k, where tau_k lowers gain[k], slows skill k
until it times out (or reverses it): a real dose-response, computed by torch
and stepped in closed loop, with known answers for the tests.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel
from safetensors.torch import save_file

from tvaudit.envs.base import ClosedLoopEnv, EnvBackend, Skill, Suite
from tvaudit.errors import TvauditError
from tvaudit.policies.base import EditablePolicy
from tvaudit.rollout.runtime import Runtime

DT = 0.05
TOL = 0.02


def goal(k: int, init_index: int) -> float:
    sign = 1.0 if init_index % 2 == 0 else -1.0
    return sign * (0.3 + 0.1 * k + 0.01 * (init_index % 5))


class PointMassEnv(ClosedLoopEnv):
    def __init__(self, skill: str, k: int, init_index: int, fault: str | None, marker: Path | None, step_sleep: float):
        self.skill, self.k, self.init_index = skill, k, init_index
        self.g = goal(k, init_index)
        self.x = 0.0
        self.fault, self.marker, self.step_sleep = fault, marker, step_sleep

    def reset(self) -> None:
        self.x = 0.0

    def observe(self) -> dict[str, np.ndarray]:
        return {"state": np.array([self.x, self.g], dtype=np.float32)}

    def step(self, action: np.ndarray) -> bool:
        if self.step_sleep:
            time.sleep(self.step_sleep)
        if self.fault == "broken" or (self.fault == "flaky" and self.marker is not None and not self.marker.exists()):
            if self.marker is not None:
                self.marker.touch()
            raise RuntimeError(f"simulated physics failure in {self.skill}/{self.init_index}")
        self.x += DT * float(np.clip(action[0], -1.0, 1.0))
        return abs(self.x - self.g) < TOL


class PointMassBackend(EnvBackend):
    name = "pointmass"

    def __init__(self, n_skills: int = 4, max_steps: int = 40, faults: dict[str, str] | None = None,
                 marker_dir: str | None = None, step_sleep: float = 0.0):
        skills = tuple(
            Skill(f"s{k}", f"reach goal {k}", paraphrases=(f"go to target {k}", f"move to spot {k}")) for k in range(n_skills)
        )
        self._suite = Suite("line", skills, max_steps)
        self.faults = faults or {}  # "skill/init" -> "flaky" | "broken"
        self.marker_dir = Path(marker_dir) if marker_dir else None
        self.step_sleep = step_sleep

    def suite(self, name: str) -> Suite:
        if name != "line":
            raise TvauditError(f"pointmass has no suite {name!r}; known: line")
        return self._suite

    def suites(self) -> list[str]:
        return ["line"]

    def make_env(self, suite: str, skill: str, init_index: int, seed: int = 0) -> ClosedLoopEnv:
        k = self.suite(suite).names.index(skill)
        key = f"{skill}/{init_index}"
        marker = self.marker_dir / key.replace("/", "_") if self.marker_dir else None
        return PointMassEnv(skill, k, init_index, self.faults.get(key), marker, self.step_sleep)


class GainPolicy(EditablePolicy):
    """action = gain[k] * tanh(4 (g - x)); k is read from the instruction's last word."""

    chunk_size = 1
    instances: list[GainPolicy] = []  # every policy built in this process, for tests of who closes what

    def __init__(self, gains: Sequence[float], nan_when: Sequence[float] | None = None):
        self.gain = torch.nn.Parameter(torch.tensor(list(gains), dtype=torch.float32), requires_grad=False)
        self.nan_when = nan_when  # (skill k, g): skill k acts NaN (its episodes error) once an edit lowers its gain to g
        self.calls = 0  # batched policy calls, for the lockstep test
        self.closed = False
        GainPolicy.instances.append(self)

    def close(self) -> None:
        self.closed = True

    def weights(self):
        return {"head.gain": self.gain.data}

    def predict(self, obs, instructions, slots=None):
        self.calls += 1
        state = torch.from_numpy(obs["state"])
        k = torch.tensor([int(s.split()[-1]) for s in instructions])
        with torch.no_grad():
            a = self.gain[k] * torch.tanh(4.0 * (state[:, 1] - state[:, 0]))
            if self.nan_when is not None:
                a[(k == int(self.nan_when[0])) & (self.gain[k] <= self.nan_when[1])] = float("nan")
        return a.numpy()[:, None, None]


def expected_success(gain: float, k: int, init_index: int, max_steps: int) -> bool:
    """The same closed loop in plain float64 python (independent of torch and the engine)."""
    g, x = goal(k, init_index), 0.0
    for _ in range(max_steps):
        a = float(np.float32(gain)) * math.tanh(4.0 * (np.float32(g) - np.float32(x)))
        x += DT * max(-1.0, min(1.0, a))
        if abs(x - g) < TOL:
            return True
    return False


def build_runtime(n_skills: int = 4, gains: Sequence[float] | None = None, max_steps: int = 40,
                  faults: dict[str, str] | None = None, marker_dir: str | None = None, step_sleep: float = 0.0,
                  goal: str | None = None, nan_when: Sequence[float] | None = None) -> Runtime:
    """gains from `gains`, or from a theta_goal checkpoint file `goal` (key head.gain), else all 1."""
    if goal is not None:
        from safetensors.torch import load_file

        gains = load_file(goal)["head.gain"].tolist()
    gains = list(gains) if gains is not None else [1.0] * n_skills
    backend = PointMassBackend(n_skills, max_steps, faults, marker_dir, step_sleep)
    identity = "gains:" + ",".join(f"{g:.6f}" for g in gains)
    return Runtime(backend, backend.suite("line"), GainPolicy(gains, nan_when), identity)


# a minimal in-place edit for the engine's own tests (the audit tests use tvaudit.vectors) ------------
class DeltaSpec(BaseModel):
    op: str = "delta"
    vector: Path
    alpha: float

    def inputs(self) -> list[Path]:
        return [self.vector]


class _Undo:
    def __init__(self, weights, saved):
        self.weights, self.saved = weights, saved

    def revert(self) -> None:
        for k, v in self.saved.items():
            self.weights[k].copy_(v)


def apply_delta(weights, spec: DeltaSpec) -> _Undo:
    from safetensors.torch import load_file

    tau = load_file(spec.vector)
    saved = {k: weights[k].clone() for k in tau}
    for k, t in tau.items():
        weights[k].sub_(spec.alpha * t)
    return _Undo(weights, saved)


def write_goal(path: Path, gains: Sequence[float]) -> Path:
    save_file({"head.gain": torch.tensor(list(gains), dtype=torch.float32)}, str(path))
    return path


def write_tau(path: Path, n_skills: int, k: int, leak: float = 0.0) -> Path:
    """tau_k: lowers gain[k] by 1 (and every other gain by `leak`)."""
    t = torch.full((n_skills,), leak, dtype=torch.float32)
    t[k] = 1.0
    save_file({"head.gain": t}, str(path))
    return path
