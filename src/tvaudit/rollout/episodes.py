"""The one episode runner: the audit's workers, the bank's no-edit evaluation and DAgger all run
their episodes through `run_episodes`, with one error policy.

An episode is (skill, init index, seed). Its env is built at the init index with the seed (for
whatever the backend randomizes beyond the init state), and its policy noise comes from
`stream_seed(episode)`, a hash of the whole key: common to every condition (paired comparisons
see the same noise) and independent across episodes. An episode that ends with an error (env /
physics exception, non-finite action, a policy that refused the batch) is rerun once on a fresh
env; if the second attempt errors too, it is returned with its error, and callers must not count
it as a trial.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from tvaudit.envs.base import ClosedLoopEnv, EnvBackend, Suite
from tvaudit.policies.base import Policy
from tvaudit.provenance import hashed_seed
from tvaudit.rollout.lockstep import EpisodeOutcome, run_lockstep

MAX_ATTEMPTS = 2  # an errored episode is retried once on a fresh env


@dataclass(frozen=True)
class Episode:
    skill: str
    init_index: int
    seed: int = 0


def stream_seed(episode: Episode) -> int:
    """The policy-noise seed of an episode: a hash of its key (63 bits)."""
    return hashed_seed(f"{episode.skill}\0{episode.init_index}\0{episode.seed}")


@dataclass(frozen=True)
class EpisodeResult:
    episode: Episode
    outcome: EpisodeOutcome
    attempt: int  # 1, or 2 for a rerun after an error
    env: ClosedLoopEnv  # the env of the final attempt (closed), e.g. for the states it recorded

    @property
    def counts(self) -> bool:
        """Whether the episode is a trial (it ended without an error)."""
        return self.outcome.error is None


def run_episodes(backend: EnvBackend, suite: Suite, policy: Policy, episodes: Sequence[Episode],
                 paraphrase: int | None = None, sink: Callable[[EpisodeResult], None] | None = None,
                 wrap: Callable[[ClosedLoopEnv], ClosedLoopEnv] | None = None) -> list[EpisodeResult]:
    """Run `episodes` in one lockstep batch (plus one batch of reruns); each final result goes to
    `sink` the moment it is known. `wrap` wraps every env (e.g. to record the states it shows)."""
    results: list[EpisodeResult] = []
    pending = list(episodes)
    for attempt in range(1, MAX_ATTEMPTS + 1):
        if not pending:
            break
        pending = _attempt(backend, suite, policy, pending, paraphrase, attempt, attempt == MAX_ATTEMPTS,
                           results, sink, wrap)
    return results


def _attempt(backend, suite, policy, pending, paraphrase, attempt, last, results, sink, wrap) -> list[Episode]:
    envs = [backend.make_env(suite.name, e.skill, e.init_index, e.seed) for e in pending]
    if wrap is not None:
        envs = [wrap(env) for env in envs]
    instructions = [suite.skill(e.skill).prompt(paraphrase) for e in pending]
    errored: list[Episode] = []

    def on_done(i: int, outcome: EpisodeOutcome) -> None:
        if outcome.error is not None and not last:
            errored.append(pending[i])
            return
        result = EpisodeResult(pending[i], outcome, attempt, envs[i])
        results.append(result)
        if sink is not None:
            sink(result)

    try:
        run_lockstep(envs, policy, instructions, suite.max_steps, on_done, [stream_seed(e) for e in pending])
    finally:
        for env in envs:
            try:
                env.close()
            except Exception:  # noqa: BLE001 - a broken env may fail to close; it is discarded anyway
                pass
    return errored
