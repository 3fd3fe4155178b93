"""Replay a stored episode and render it: the same condition, skill, init index and seed, through the
one episode runner, with every frame rendered offscreen, into an MP4.

The run directory's store holds everything a replay needs: the plan (its policy source), the
policy identity, and each condition's edit spec with the sha256 of its inputs. The replay rebuilds
the runtime as a worker does, checks that the condition still has the same content id (same spec,
same input files, same theta_goal), applies the edit in place, runs the episode alone and reverts.
The embedded benchmark is deterministic, so the replay ends as the stored episode did; `matches`
says whether it did (success, step count, error or not), and a mismatch is reported, never hidden.
An episode that ran in a lockstep batch of many envs is replayed in a batch of one: the flow head
is batch-invariant by construction, the l1 and discrete heads' batched forward pass may differ from
a single-row one in the last bits (rollout/lockstep; it has not changed a demo outcome so far).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tvaudit.audit.export import condition_labels
from tvaudit.audit.runner import stored_plan
from tvaudit.audit.sources import resolve_sources
from tvaudit.envs.base import ClosedLoopEnv
from tvaudit.errors import TvauditError
from tvaudit.files import atomic_path
from tvaudit.rollout.conditions import FileHasher, make_condition
from tvaudit.rollout.episodes import Episode, run_episodes
from tvaudit.rollout.lockstep import EpisodeOutcome
from tvaudit.rollout.runtime import Runtime
from tvaudit.rollout.store import ConditionRow, EpisodeRecord, ResultsStore
from tvaudit.rundir import STORE
from tvaudit.vectors.spec import parse_spec

DEFAULT_SIZE = 320
DEFAULT_FPS = 40  # Meta-World steps 80 times a simulated second: half speed, an episode of 300 steps lasts 7.5 s


class FrameRecorder(ClosedLoopEnv):
    """Passes an env through and renders a frame after its reset and after every `every`-th step."""

    def __init__(self, inner: ClosedLoopEnv, size: int, camera: str | None, every: int = 1):
        self.inner, self.skill, self.init_index = inner, inner.skill, inner.init_index
        self.size, self.camera, self.every = size, camera, every
        self.frames: list[np.ndarray] = []
        self.error: Exception | None = None  # a failed render, kept apart: it must not end the episode
        self._steps = 0

    def _frame(self) -> None:
        if self.error is not None:
            return
        try:
            frame = self.inner.render(self.size, self.camera)
        except Exception as e:  # noqa: BLE001 - reported by the replay, after the episode
            self.error = e
            return
        if frame is not None:
            self.frames.append(frame)

    def reset(self) -> None:
        self.inner.reset()
        self._steps = 0
        self._frame()

    def observe(self) -> dict[str, np.ndarray]:
        return self.inner.observe()

    def step(self, action: np.ndarray) -> bool:
        success = self.inner.step(action)
        self._steps += 1
        if success or self._steps % self.every == 0:
            self._frame()
        return success

    def close(self) -> None:
        self.inner.close()


@dataclass(frozen=True)
class Replay:
    label: str
    condition_id: str
    episode: Episode
    stored: EpisodeRecord
    outcome: EpisodeOutcome
    frames: int
    path: Path | None = None

    @property
    def matches(self) -> bool:
        """Whether the replay ended as the stored episode: same success, same step, both with or without error."""
        s, o = self.stored, self.outcome
        return s.success == o.success and s.steps == o.steps and (s.error is None) == (o.error is None)

    def to_json(self) -> dict:
        def outcome(x) -> dict:
            return {"success": x.success, "steps": x.steps, "error": x.error}

        return {"label": self.label, "condition_id": self.condition_id, "skill": self.episode.skill,
                "init_index": self.episode.init_index, "seed": self.episode.seed, "stored": outcome(self.stored),
                "replayed": outcome(self.outcome), "matches": self.matches, "frames": self.frames,
                "path": None if self.path is None else str(self.path)}


def describe(x: EpisodeRecord | EpisodeOutcome) -> str:
    if x.error is not None:
        return f"error ({x.error})"
    return f"success at step {x.steps}" if x.success else f"failure after {x.steps} steps"


def find_condition(store: ResultsStore, condition: str, run_dir: Path) -> ConditionRow:
    """The stored condition with this label (any the run's entries gave it, e.g. `neg_reach` or `neg_reach@a1`
    for the one condition) or condition id."""
    rows = store.conditions()
    labels = condition_labels(run_dir)
    matches = [r for r in rows.values() if condition in (r.label, r.condition_id, *labels.get(r.condition_id, ()))]
    if not matches:
        known = sorted({r.label for r in rows.values()} | {x for ls in labels.values() for x in ls})
        raise TvauditError(f"{run_dir}: no condition {condition!r}; stored: {', '.join(known)}")
    if len(matches) > 1:
        raise TvauditError(f"{run_dir}: {len(matches)} conditions are labelled {condition!r} (ids "
                           f"{', '.join(r.condition_id for r in matches)}); name one by its id")
    return matches[0]


def find_episode(store: ResultsStore, row: ConditionRow, skill: str, init_index: int, seed: int,
                 run_dir: Path) -> EpisodeRecord:
    stored = store.episodes([row.condition_id])
    for e in stored:
        if (e.skill, e.init_index, e.seed) == (skill, init_index, seed):
            return e
    skills = sorted({e.skill for e in stored})
    indices = sorted({e.init_index for e in stored if e.skill == skill})
    raise TvauditError(f"{run_dir}: condition {row.label!r} has no stored episode ({skill}, init {init_index}, seed "
                       f"{seed}); it has skills {', '.join(skills) or 'none'}"
                       + (f", and {skill} at init indices {_ranges(indices)}" if indices else ""))


def _ranges(values: list[int]) -> str:
    """[0, 1, 2, 3, 20, 21] -> '0-3, 20-21'."""
    spans: list[list[int]] = []
    for v in values:
        if spans and v == spans[-1][1] + 1:
            spans[-1][1] = v
        else:
            spans.append([v, v])
    return ", ".join(f"{a}-{b}" if a != b else f"{a}" for a, b in spans)


@dataclass
class ReplayRun:
    """A run directory opened for replays: its store (read-only), plan and one resident runtime."""

    run_dir: Path
    store: ResultsStore
    runtime: Runtime
    applier: Callable
    seeds: list[int]
    hasher: FileHasher = field(default_factory=FileHasher)

    @classmethod
    def open(cls, run_dir: str | Path) -> ReplayRun:
        from tvaudit.envs.render import choose_gl

        choose_gl()  # before the runtime imports MuJoCo, which fixes its GL backend then
        run_dir = Path(run_dir)
        plan = stored_plan(run_dir)
        store = ResultsStore(run_dir / STORE, create=False, read_only=True)
        try:
            src = resolve_sources(plan, build=False)  # a bank must still be built, as the run left it
            runtime = src.runtime.build()
            recorded = store.get_meta("policy_identity")
            if recorded is not None and recorded != runtime.identity:
                raise TvauditError(f"{run_dir}: the run's theta_goal was {recorded}, the plan's source now gives "
                                   f"{runtime.identity}; a replay would not be the stored episode")
        except BaseException:
            store.close()
            raise
        return cls(run_dir, store, runtime, src.runtime.applier(), list(plan.seeds))

    def close(self) -> None:
        self.runtime.policy.close()
        self.store.close()

    def __enter__(self) -> ReplayRun:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _spec(self, row: ConditionRow):
        data = json.loads(row.spec)
        spec = None if data["edit"] is None else parse_spec(data["edit"], f"{self.run_dir}: condition {row.label!r}")
        again = make_condition(row.label, spec, self.runtime.identity, self.hasher, row.target, data["paraphrase"])
        if again.condition_id != row.condition_id:
            raise TvauditError(f"{self.run_dir}: condition {row.label!r} now has content id {again.condition_id}, "
                               f"stored as {row.condition_id}: an input file changed since the run "
                               f"({', '.join(row.inputs) or 'no inputs'}); a replay would not be the stored episode")
        return spec, data["paraphrase"]

    def replay(self, condition: str, skill: str, init_index: int, seed: int | None = None, out: Path | None = None,
               size: int = DEFAULT_SIZE, camera: str | None = None, fps: int = DEFAULT_FPS, every: int = 1) -> Replay:
        """Replay one stored episode, rendering it into `out` (an MP4) when given."""
        if size < 16 or size % 16 or every < 1 or fps < 1:
            raise TvauditError(f"the frame size must be a multiple of 16 (H.264 macroblocks), every and fps >= 1 "
                               f"(got size {size}, every {every}, fps {fps})")
        seed = self.seeds[0] if seed is None else seed
        row = find_condition(self.store, condition, self.run_dir)
        stored = find_episode(self.store, row, skill, init_index, seed, self.run_dir)
        spec, paraphrase = self._spec(row)
        recorders: list[FrameRecorder] = []

        def wrap(env: ClosedLoopEnv) -> ClosedLoopEnv:
            recorders.append(FrameRecorder(env, size, camera, every) if out is not None else env)
            return recorders[-1]

        edit = None if spec is None else self.applier(self.runtime.policy.weights(), spec)
        try:
            results = run_episodes(self.runtime.backend, self.runtime.suite, self.runtime.policy,
                                   [Episode(skill, init_index, seed)], paraphrase, wrap=wrap)
        finally:
            if edit is not None:
                edit.revert()
        frames = recorders[-1].frames if out is not None else []
        if out is not None:
            if recorders[-1].error is not None:
                raise TvauditError(f"{out}: cannot render {skill}: {recorders[-1].error}")
            write_mp4(frames, out, fps)
        return Replay(row.label, row.condition_id, Episode(skill, init_index, seed), stored, results[-1].outcome,
                      len(frames), out)


def write_mp4(frames: list[np.ndarray], path: Path, fps: int) -> Path:
    """H.264 in an MP4 (yuv420p, playable in browsers), written atomically."""
    import imageio_ffmpeg

    if not frames:
        raise TvauditError(f"{path}: no frame was rendered")
    h, w = frames[0].shape[:2]
    with atomic_path(path) as tmp:
        writer = imageio_ffmpeg.write_frames(str(tmp), (w, h), fps=fps, codec="libx264", pix_fmt_in="rgb24",
                                             pix_fmt_out="yuv420p", macro_block_size=16, ffmpeg_log_level="error",
                                             output_params=["-f", "mp4", "-movflags", "+faststart", "-fflags",
                                                            "+bitexact"])
        writer.send(None)
        for f in frames:
            writer.send(np.ascontiguousarray(f))
        writer.close()
    return Path(path)
