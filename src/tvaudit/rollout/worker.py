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

from tvaudit.envs.base import ClosedLoopEnv
from tvaudit.envs.lockstep import EpisodeOutcome, run_lockstep
from tvaudit.rollout.conditions import Condition
from tvaudit.rollout.runtime import Runtime, RuntimeSpec
from tvaudit.threads import torch_threads
from tvaudit.rollout.store import EpisodeRecord

MAX_ATTEMPTS = 2  # an env / physics error is retried once on a fresh env


@dataclass(frozen=True)
class WorkUnit:
    """The unit of work: one condition, one skill, a list of (init index, seed) episodes."""

    condition: Condition
    skill: str
    episodes: tuple[tuple[int, int], ...]


Batch = tuple[WorkUnit, ...]  # units of one condition, run in one lockstep call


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

    @staticmethod
    def _close(envs: Sequence[ClosedLoopEnv]) -> None:
        for env in envs:
            try:
                env.close()
            except Exception:  # noqa: BLE001 - a broken env may fail to close; it is discarded anyway
                pass

    # episodes ---------------------------------------------------------------
    def run(self, batch: Batch, sink: Callable[[EpisodeRecord], None] | None = None) -> list[EpisodeRecord]:
        """Run every episode of the batch; each finished episode goes to sink at once.

        A first-attempt error is not sunk: the episode is rerun on a fresh env and only
        the second attempt's outcome (success, failure or error) is recorded.
        """
        if not batch:
            return []
        with torch_threads(self._threads):
            return self._run(batch, sink)

    def _run(self, batch: Batch, sink: Callable[[EpisodeRecord], None] | None) -> list[EpisodeRecord]:
        condition = batch[0].condition
        assert all(u.condition.condition_id == condition.condition_id for u in batch), "a batch holds one condition"
        self._switch(condition)
        pending = [(u.skill, init, seed) for u in batch for (init, seed) in u.episodes]
        records: list[EpisodeRecord] = []  # errored attempts are rerun on fresh envs (`make_env` again)
        for attempt in range(1, MAX_ATTEMPTS + 1):
            if not pending:
                break
            pending = self._run_attempt(condition, pending, attempt, records, sink, last=attempt == MAX_ATTEMPTS)
        return records

    def _run_attempt(self, condition, pending, attempt, records, sink, last) -> list[tuple[str, int, int]]:
        suite = self.runtime.suite
        backend = self.runtime.backend
        envs = [backend.make_env(suite.name, skill, init) for skill, init, _ in pending]
        instructions = [suite.skill(skill).prompt(condition.paraphrase) for skill, _, _ in pending]
        errored: list[tuple[str, int, int]] = []

        def on_done(i: int, out: EpisodeOutcome) -> None:
            skill, init, seed = pending[i]
            if out.error is not None and not last:
                errored.append(pending[i])
                return
            rec = EpisodeRecord(condition.condition_id, skill, init, seed, bool(out.success), out.steps, out.wall_s,
                                out.error, attempt, suite.max_steps)
            records.append(rec)
            if sink is not None:
                sink(rec)

        try:
            run_lockstep(envs, self.runtime.policy, instructions, suite.max_steps, on_done)
        finally:
            self._close(envs)  # an errored episode is retried on a fresh env of the next attempt
        return errored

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
