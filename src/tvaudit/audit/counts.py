"""What the store holds, counted: built once per round of a run (and once for its outputs).

A cell's count is over the plan's init indices and seeds of one condition and skill: episodes
without an error are trials; errored ones are kept apart (they are reported, never counted);
absent ones are missing (still to roll out).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from tvaudit.rollout.store import EpisodeRecord, ResultsStore


@dataclass(frozen=True)
class Count:
    successes: int
    trials: int
    errors: tuple[EpisodeRecord, ...]
    missing: int


class CountsView:
    def __init__(self, episodes: Iterable[EpisodeRecord], seeds: Sequence[int]):
        self._episodes = {e.key: e for e in episodes}
        self._seeds = tuple(seeds)

    @classmethod
    def from_store(cls, store: ResultsStore | None, seeds: Sequence[int]) -> CountsView:
        return cls(store.episodes() if store is not None else (), seeds)

    def __len__(self) -> int:
        return len(self._episodes)

    def count(self, condition_id: str, skill: str, indices: Sequence[int]) -> Count:
        successes = trials = missing = 0
        errors = []
        for i in indices:
            for seed in self._seeds:
                e = self._episodes.get((condition_id, skill, i, seed))
                if e is None:
                    missing += 1
                elif e.error is not None:
                    errors.append(e)
                else:
                    trials += 1
                    successes += int(e.success)
        return Count(successes, trials, tuple(errors), missing)

    def errored(self) -> list[EpisodeRecord]:
        """Every stored episode that ended with an error (none of them is a trial)."""
        return [e for e in self._episodes.values() if e.error is not None]
