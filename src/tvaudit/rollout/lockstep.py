"""Step many envs in lockstep with one batched policy call per step.

Each env keeps a queue of pending actions (from the policy's action chunks);
at every step the envs whose queue is empty are observed and queried together,
each row naming its env's slot, so a stochastic policy draws every episode's
noise from that episode's own stream (`seeds`, one per env). An env stops at
its first success (success is not sticky in Meta-World) or at the step limit.

An exception inside one env ends that episode with `error` set, and so does an
action that is not finite (a broken edit must never pass for a failed
episode) or a policy call that refuses its batch with a TvauditError (a served
policy's error reply); the other episodes continue.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from tvaudit.envs.base import ClosedLoopEnv
from tvaudit.errors import TvauditError
from tvaudit.policies.base import Policy


@dataclass(frozen=True)
class EpisodeOutcome:
    success: bool
    steps: int
    wall_s: float
    error: str | None = None


def stack_obs(observations: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.stack([o[k] for o in observations]) for k in observations[0]}


def run_lockstep(
    envs: Sequence[ClosedLoopEnv],
    policy: Policy,
    instructions: Sequence[str],
    max_steps: int,
    on_done: Callable[[int, EpisodeOutcome], None] | None = None,
    seeds: Sequence[int] | None = None,
) -> list[EpisodeOutcome]:
    """Run one episode in each env; returns outcomes in env order.

    seeds: the noise-stream seed of each env's episode (policy.reset(seeds)); on_done(i, outcome)
    is called as soon as env i finishes, so callers can commit each episode at once.
    """
    n = len(envs)
    if seeds is not None and len(seeds) != n:
        raise ValueError(f"{len(seeds)} seeds for {n} envs")
    outcomes: list[EpisodeOutcome | None] = [None] * n
    queues: list[deque] = [deque() for _ in range(n)]
    steps = [0] * n
    start = time.perf_counter()
    t0 = [start] * n

    def finish(i: int, success: bool, error: str | None = None) -> None:
        outcomes[i] = EpisodeOutcome(success, steps[i], time.perf_counter() - t0[i], error)
        if on_done is not None:
            on_done(i, outcomes[i])

    policy.reset(seeds)
    for i, env in enumerate(envs):
        t0[i] = time.perf_counter()
        try:
            env.reset()
        except Exception as e:  # a physics / env failure is an outcome, not a crash
            finish(i, False, f"reset: {type(e).__name__}: {e}")

    while True:
        active = [i for i in range(n) if outcomes[i] is None]
        if not active:
            break
        need = [i for i in active if not queues[i]]
        if need:
            observed = []
            for i in need:
                try:
                    observed.append((i, envs[i].observe()))
                except Exception as e:
                    finish(i, False, f"observe: {type(e).__name__}: {e}")
            if observed:
                _query(policy, observed, instructions, queues, steps, finish)
        for i in active:
            if outcomes[i] is not None:
                continue
            try:
                success = envs[i].step(queues[i].popleft())
            except Exception as e:
                steps[i] += 1
                finish(i, False, f"step {steps[i]}: {type(e).__name__}: {e}")
                continue
            steps[i] += 1
            if success:
                finish(i, True)
            elif steps[i] >= max_steps:
                finish(i, False)
    return outcomes  # type: ignore[return-value]


def _query(policy: Policy, observed, instructions, queues, steps, finish) -> None:
    """One batched policy call for the observed envs; their action chunks join their queues."""
    idx = [i for i, _ in observed]
    try:
        chunks = np.asarray(policy.predict(stack_obs([o for _, o in observed]), [instructions[i] for i in idx], idx))
    except TvauditError as e:
        for i in idx:
            finish(i, False, f"policy at step {steps[i]}: {e}")
        return
    if chunks.ndim != 3 or chunks.shape[0] != len(idx):
        raise ValueError(f"policy returned shape {chunks.shape}, expected [{len(idx)}, chunk, action_dim]")
    for row, i in enumerate(idx):
        if not np.isfinite(chunks[row]).all():
            finish(i, False, f"policy at step {steps[i]}: non-finite action {chunks[row].tolist()}")
        else:
            queues[i].extend(chunks[row])
