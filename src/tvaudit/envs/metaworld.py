"""Meta-World (v3, goal-observable, state observations) as the embedded env backend.

Its suites (mt10, button, pretrain) are envs.metaworld_suites'. Init index k of a skill is Meta-World's fixed initial state for
seed k (the state a freshly built `env(seed=k)` resets to). Indices 0-19 are the selection split, 20-39
the held-out split; demonstrations use indices from 1000 up, so they never overlap.

The backend runs every sim of a skill on one shared compiled model (envs.metaworld_sim) and keeps closed
simulators per skill, re-targeting one to another init index instead of building a new one. A later reset
to an initial state puts back what its first reset left (envs.metaworld_reset): 0.7 ms instead of 7-8 ms,
the same state bit for bit.
"""

from __future__ import annotations

import threading
from collections import OrderedDict, defaultdict

import numpy as np

from tvaudit.envs.base import ClosedLoopEnv, EnvBackend, Skill, Suite
from tvaudit.envs.metaworld_reset import ResetSnapshot, capture, restore
from tvaudit.envs.metaworld_sim import WRITTEN_MODEL_FIELDS, SharedModel, build_sim, retarget_sim
from tvaudit.envs.metaworld_success import step_success
from tvaudit.envs.metaworld_suites import META_WORLD_STEP_CAP, meta_world_suites
from tvaudit.envs.render import check_gl
from tvaudit.errors import TvauditError

DEFAULT_CAMERA = "corner"  # the table, the arm and the object from the front corner
OBS_DIM = 39
ACTION_DIM = 4


class MetaWorldEnv(ClosedLoopEnv):
    """One skill at one fixed initial state; success is Meta-World's success flag at the current step."""

    def __init__(self, backend: MetaWorldBackend, skill: str, init_index: int):
        self.skill = skill
        self.init_index = init_index
        self._backend = backend
        self._sim = None
        self._obs: np.ndarray | None = None
        self._t = 0
        self._renderer = None  # a mujoco.Renderer, made on the first render()
        self._renderer_size = 0

    def reset(self) -> None:
        if self._sim is None:
            self._sim = self._backend._acquire(self.skill, self.init_index)
        with self._sim._shared.use(self._sim):
            obs = self._backend._reset(self._sim, self.skill, self.init_index)
        self._obs = np.asarray(obs, dtype=np.float32)
        self._t = 0

    def observe(self) -> dict[str, np.ndarray]:
        if self._obs is None:
            raise TvauditError(f"{self.skill}[{self.init_index}]: observe() before reset()")
        return {"state": self._obs.copy()}

    def step(self, action: np.ndarray) -> bool:
        if self._obs is None:
            raise TvauditError(f"{self.skill}[{self.init_index}]: step() before reset()")
        if self._t >= META_WORLD_STEP_CAP:
            raise TvauditError(
                f"{self.skill}[{self.init_index}]: Meta-World episodes end at {META_WORLD_STEP_CAP} steps; "
                "reset() first")
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(ACTION_DIM), -1.0, 1.0)
        with self._sim._shared.use(self._sim):
            obs, success = step_success(self._sim, self.skill, a)
        self._t += 1
        self._obs = np.asarray(obs, dtype=np.float32)
        return success

    def render(self, size: int, camera: str | None = None) -> np.ndarray | None:
        """A frame from one of Meta-World's cameras (default `corner`); the corner cameras are mounted upside
        down, so their frames are turned. Shadows, reflections and multisampling are off: 5-10x faster."""
        import mujoco

        if self._sim is None:
            return None
        camera = camera or DEFAULT_CAMERA
        names = [self._sim.model.camera(i).name for i in range(self._sim.model.ncam)]
        if camera not in names:
            raise TvauditError(f"no camera {camera!r} in Meta-World's {self.skill}; cameras: {', '.join(names)}")
        if self._renderer is None or self._renderer_size != size:
            check_gl()
            if self._renderer is not None:
                self._renderer.close()
            self._sim.model.vis.quality.offsamples = 0  # visual only: the physics never reads it
            self._renderer = mujoco.Renderer(self._sim.model, size, size)
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
                self._renderer.scene.flags[flag] = False
            self._renderer_size = size
        with self._sim._shared.use(self._sim):
            self._renderer.update_scene(self._sim.data, camera=camera)
        frame = self._renderer.render()
        return np.ascontiguousarray(frame[::-1, ::-1]) if camera.startswith("corner") else frame.copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._sim is not None:
            self._backend._release(self.skill, self._sim)
            self._sim = None
        self._obs = None


class MetaWorldBackend(EnvBackend):
    name = "metaworld"
    stochastic = False  # an init index fixes the whole episode: the seed changes nothing

    def __init__(self, pool_size: int = 256, reset_snapshots: int = 512):
        self._suites = meta_world_suites()
        self._pool: dict[str, list] = defaultdict(list)  # closed simulators per skill, reused by later envs
        self._models: dict[str, SharedModel] = defaultdict(SharedModel)  # every sim of a skill runs on one model
        self._pool_size = pool_size
        # (skill, init index) -> its frozen random vector: a re-targeted sim sets it instead of drawing it
        # again, which saves a reset (half of the resets an episode costs)
        self._rand_vecs: dict[tuple[str, int], np.ndarray] = {}
        # (skill, init index) -> what its first reset left (envs.metaworld_reset), about 0.65 MB each; past
        # `reset_snapshots` the least recently used is dropped (an audit's worker holds 400 for mt10's 40 indices)
        self._resets: OrderedDict[tuple[str, int], ResetSnapshot] = OrderedDict()
        self._max_resets = reset_snapshots
        self._lock = threading.Lock()

    def suites(self) -> list[str]:
        return list(self._suites)

    def suite(self, name: str) -> Suite:
        if name not in self._suites:
            raise TvauditError(f"unknown Meta-World suite {name!r}; known suites: {', '.join(self._suites)}")
        return self._suites[name]

    def skill(self, suite: str, skill: str) -> Skill:
        s = self.suite(suite)
        if skill not in s.names:
            raise TvauditError(f"unknown skill {skill!r} in suite {suite!r}; known skills: {', '.join(s.names)}")
        return s.skill(skill)

    def obs_spec(self, suite: str) -> dict[str, tuple[tuple[int, ...], str]]:
        self.suite(suite)
        return {"state": ((OBS_DIM,), "float32")}

    def make_env(self, suite: str, skill: str, init_index: int, seed: int = 0) -> MetaWorldEnv:
        self.skill(suite, skill)
        if isinstance(init_index, bool) or not isinstance(init_index, (int, np.integer)) or init_index < 0:
            raise TvauditError(f"init index must be a non-negative integer (got {init_index!r})")
        return MetaWorldEnv(self, skill, int(init_index))

    def _acquire(self, skill: str, init_index: int):
        with self._lock:
            sim = self._pool[skill].pop() if self._pool[skill] else None
            rand_vec = self._rand_vecs.get((skill, init_index))
            shared = self._models[skill]
        if sim is None:
            sim = build_sim(skill, init_index, shared)
        else:
            with sim._shared.use(sim):
                retarget_sim(sim, init_index, rand_vec)
        if rand_vec is None:
            with self._lock:
                self._rand_vecs[skill, init_index] = sim._last_rand_vec.copy()
        return sim

    def _reset(self, sim, skill: str, init_index: int) -> np.ndarray:
        """`sim.reset()` for a sim at `init_index` (the caller holds its model): the first reset of each initial
        state runs, later ones put its snapshot back."""
        key = (skill, init_index)
        with self._lock:
            snapshot = self._resets.get(key)
            if snapshot is not None:
                self._resets.move_to_end(key)
        if snapshot is not None:
            return restore(sim, snapshot)
        obs, _ = sim.reset()
        snapshot = capture(sim, obs, WRITTEN_MODEL_FIELDS) if self._max_resets > 0 else None
        if snapshot is not None:
            with self._lock:
                self._resets[key] = snapshot
                while len(self._resets) > self._max_resets:
                    self._resets.popitem(last=False)
        return obs

    def _release(self, skill: str, sim) -> None:
        with self._lock:
            if len(self._pool[skill]) < self._pool_size:
                self._pool[skill].append(sim)
                return
        sim.close()
