"""A rollout worker: one resident policy, edits applied in place, episodes run in lockstep.

The worker keeps the current condition's edit applied across consecutive
batches of that condition and reverts it (exactly) before the next one, so a
condition costs one apply and one revert however its episodes are batched.
A batch's envs are closed when it ends: backends keep closed simulators in a
pool and re-target them (Meta-World, LIBERO), so memory stays at one batch of
simulators instead of one per (skill, init index) ever seen.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from tvaudit.rollout.conditions import Condition
from tvaudit.rollout.episodes import Episode, EpisodeResult, run_episodes
from tvaudit.rollout.runtime import Runtime, RuntimeSpec
from tvaudit.rollout.store import EpisodeRecord
from tvaudit.threads import torch_threads


@dataclass(frozen=True)
class Batch:
    """The unit of work: episodes of one condition, run in one lockstep call."""

    condition: Condition
    episodes: tuple[Episode, ...]


class ResidentWorker:
    def __init__(self, spec: RuntimeSpec, runtime: Runtime | None = None):
        self.runtime: Runtime = runtime or spec.build()  # a prebuilt runtime: the in-process executor's
        self._threads = spec.torch_threads
        self._apply = spec.applier()
        self._condition_id: str | None = None
        self._edit = None

    # edits ------------------------------------------------------------------
    def _switch(self, condition: Condition) -> None:
        if condition.condition_id == self._condition_id:
            return
        self.revert()
        if condition.spec is not None:
            self._edit = self._apply(self.runtime.policy.weights(), condition.spec)
        self._condition_id = condition.condition_id

    def revert(self) -> None:
        """Undo the applied edit (if any): the resident policy is theta_goal again, bit for bit."""
        if self._edit is not None:
            self._edit.revert()
        self._edit = None
        self._condition_id = None

    # episodes ---------------------------------------------------------------
    def run(self, batch: Batch, sink: Callable[[EpisodeRecord], None] | None = None) -> list[EpisodeRecord]:
        """Run every episode of the batch in one lockstep call; each finished episode goes to sink at once.

        An errored episode is rerun once on a fresh env (rollout.episodes); only its final attempt's
        outcome (success, failure or error) is recorded.
        """
        if not batch.episodes:
            return []
        condition = batch.condition
        suite = self.runtime.suite
        records: list[EpisodeRecord] = []

        def record(r: EpisodeResult) -> None:
            e, out = r.episode, r.outcome
            rec = EpisodeRecord(condition.condition_id, e.skill, e.init_index, e.seed, out.success, out.steps,
                                out.wall_s, out.error, r.attempt, suite.max_steps)
            records.append(rec)
            if sink is not None:
                sink(rec)

        with torch_threads(self._threads):
            self._switch(condition)
            run_episodes(self.runtime.backend, suite, self.runtime.policy, batch.episodes, condition.paraphrase, record)
        return records

    def close(self) -> None:
        self.revert()


def run_batches(spec: RuntimeSpec, batches: Sequence[Batch], sink: Callable[[EpisodeRecord], None],
                runtime: Runtime | None = None) -> None:
    """Build a worker (or use `runtime`), run the batches in order, revert and close (the in-process path)."""
    worker = ResidentWorker(spec, runtime=runtime)
    try:
        for batch in batches:
            worker.run(batch, sink)
    finally:
        worker.close()
