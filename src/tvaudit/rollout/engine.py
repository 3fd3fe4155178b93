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
from tvaudit.rollout.episodes import Episode
from tvaudit.rollout.executors import Executor
from tvaudit.rollout.store import EpisodeRecord, ResultsStore
from tvaudit.rollout.worker import Batch

DEFAULT_BATCH_EPISODES = 100  # envs per lockstep call: one policy call per step for all of them


@dataclass(frozen=True)
class Request:
    condition: Condition
    skills: tuple[str, ...]
    init_indices: tuple[int, ...]
    seeds: tuple[int, ...] = (0,)

    def episodes(self) -> list[Episode]:
        return [Episode(s, i, seed) for s in self.skills for i in self.init_indices for seed in self.seeds]

    def keys(self) -> list[tuple[str, str, int, int]]:
        cid = self.condition.condition_id
        return [(cid, e.skill, e.init_index, e.seed) for e in self.episodes()]


def make_batches(requests: Sequence[Request], done: set, batch_episodes: int = DEFAULT_BATCH_EPISODES) -> list[Batch]:
    """Missing episodes of each condition, in request order, cut into lockstep batches of one condition."""
    if batch_episodes < 1:
        raise TvauditError(f"batch_episodes must be >= 1 (got {batch_episodes})")
    by_condition: dict[str, tuple[Condition, dict[Episode, None]]] = {}
    for req in requests:
        cond, missing = by_condition.setdefault(req.condition.condition_id, (req.condition, {}))
        cid = cond.condition_id
        for e in req.episodes():
            if (cid, e.skill, e.init_index, e.seed) not in done:
                missing[e] = None  # insertion-ordered set: a repeated episode is run once
    batches: list[Batch] = []
    for cond, missing in by_condition.values():
        episodes = sorted(missing, key=_skill_order(missing))
        for start in range(0, len(episodes), batch_episodes):
            batches.append(Batch(cond, tuple(episodes[start:start + batch_episodes])))
    return batches


def _skill_order(episodes) -> Callable[[Episode], int]:
    """Group a condition's episodes by skill, skills in order of first request (stable within a skill)."""
    first: dict[str, int] = {}
    for e in episodes:
        first.setdefault(e.skill, len(first))
    return lambda e: first[e.skill]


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
