"""The rollout engine: requests for episodes -> batches -> an executor -> the store.

A Request asks for every (skill, init index, seed) of one condition. The engine
registers the condition, drops the episodes the store already holds (so a
rerun or a resume does only what is missing), cuts the rest into batches of one
condition (at most `batch_episodes` envs per lockstep call) and hands them to
the executor. Errored episodes (env / physics exceptions that failed twice) are
stored with their message; they are not trials: cells count only episodes
without error, and the errors are reported apart.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

from tvaudit.errors import TvauditError
from tvaudit.rollout.conditions import Condition
from tvaudit.rollout.executors import Executor
from tvaudit.rollout.store import EpisodeRecord, ResultsStore
from tvaudit.rollout.worker import Batch, WorkUnit

DEFAULT_BATCH_EPISODES = 100  # envs per lockstep call: one policy call per step for all of them


@dataclass(frozen=True)
class Request:
    condition: Condition
    skills: tuple[str, ...]
    init_indices: tuple[int, ...]
    seeds: tuple[int, ...] = (0,)

    def keys(self) -> list[tuple[str, str, int, int]]:
        cid = self.condition.condition_id
        return [(cid, s, i, seed) for s in self.skills for i in self.init_indices for seed in self.seeds]


def make_batches(requests: Sequence[Request], done: set, batch_episodes: int = DEFAULT_BATCH_EPISODES) -> list[Batch]:
    """Missing episodes of each condition, in request order, cut into lockstep batches of one condition."""
    if batch_episodes < 1:
        raise TvauditError(f"batch_episodes must be >= 1 (got {batch_episodes})")
    by_condition: dict[str, tuple[Condition, dict[str, list[tuple[int, int]]]]] = {}
    for req in requests:
        cond, per_skill = by_condition.setdefault(req.condition.condition_id, (req.condition, {}))
        for cid, skill, init, seed in req.keys():
            if (cid, skill, init, seed) in done:
                continue
            eps = per_skill.setdefault(skill, [])
            if (init, seed) not in eps:
                eps.append((init, seed))
    batches: list[Batch] = []
    for cond, per_skill in by_condition.values():
        current: list[WorkUnit] = []
        room = batch_episodes
        for skill, eps in per_skill.items():
            while eps:
                take, eps = eps[:room], eps[room:]
                current.append(WorkUnit(cond, skill, tuple(take)))
                room -= len(take)
                if room == 0:
                    batches.append(tuple(current))
                    current, room = [], batch_episodes
        if current:
            batches.append(tuple(current))
    return batches


@dataclass
class Progress:
    """What the engine reports after every episode (a CLI turns it into a progress bar)."""

    total: int
    done: int = 0
    successes: int = 0
    errors: int = 0
    skipped: int = 0  # already in the store when the run started
    listeners: list[Callable[[Progress], None]] = field(default_factory=list)

    def add(self, rec: EpisodeRecord) -> None:
        self.done += 1
        self.successes += int(rec.success)
        self.errors += int(rec.error is not None)
        for f in self.listeners:
            f(self)


class Engine:
    def __init__(self, store: ResultsStore, executor: Executor, batch_episodes: int = DEFAULT_BATCH_EPISODES,
                 on_progress: Callable[[Progress], None] | None = None):
        self.store = store
        self.executor = executor
        self.batch_episodes = batch_episodes
        self.on_progress = on_progress

    def run(self, requests: Iterable[Request]) -> Progress:
        """Run every missing episode of the requests; returns the progress counters of this call."""
        requests = list(requests)
        for req in requests:
            self.store.add_condition(req.condition.row())
        done = self.store.done_keys()
        wanted = {k for r in requests for k in r.keys()}
        batches = make_batches(requests, done, self.batch_episodes)
        progress = Progress(total=len(wanted), skipped=len(wanted & done))
        if self.on_progress:
            progress.listeners.append(self.on_progress)
            self.on_progress(progress)

        def on_episode(rec: EpisodeRecord) -> None:
            if not self.executor.worker_commits:
                self.store.add_episode(rec)
            progress.add(rec)

        if batches:
            self.executor.run(batches, on_episode)
        return progress
