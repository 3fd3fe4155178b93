"""Executors: where batches of episodes run (in-process, a local process pool, Ray).

All three take the same batches and call on_episode(record) in the driver for
every finished episode. Who commits:
- local: the driver, per episode, the moment it ends (on_episode);
- process: each worker commits its own episodes to the WAL store as they end
  (same machine, so a killed driver loses nothing a worker finished);
  the driver only counts them;
- ray: workers may sit on other machines without the run directory, so they
  return a batch's records and the driver commits them on arrival.
Batches are the same whatever the executor, so each lockstep call sees the same
envs and the same policy batches: a deterministic env gives identical results.
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, wait
from pathlib import Path

from tvaudit.errors import TvauditError
from tvaudit.rollout.pool import close_pool, spawn_pool
from tvaudit.rollout.runtime import Runtime, RuntimeSpec
from tvaudit.rollout.store import EpisodeRecord, ResultsStore
from tvaudit.rollout.worker import Batch, ResidentWorker, run_batches

OnEpisode = Callable[[EpisodeRecord], None]


class Executor(ABC):
    name: str
    worker_commits: bool = False  # True: workers write the store themselves, the driver must not

    def __init__(self, runtime: RuntimeSpec, store_path: Path):
        self.runtime = runtime
        self.store_path = Path(store_path)

    @abstractmethod
    def run(self, batches: Sequence[Batch], on_episode: OnEpisode) -> None:
        """Run every batch; on_episode is called in the driver for each finished episode."""

    def close(self) -> None:
        """Release workers."""

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LocalExecutor(Executor):
    name = "local"

    def __init__(self, runtime: RuntimeSpec, store_path: Path, resident: Runtime | None = None):
        super().__init__(runtime, store_path)
        self.resident = resident  # the driver's own runtime, reused instead of building a second one

    def run(self, batches: Sequence[Batch], on_episode: OnEpisode) -> None:
        run_batches(self.runtime, batches, on_episode, self.resident)


# process pool ---------------------------------------------------------------
_worker: ResidentWorker | None = None  # the one resident policy of a pool worker process
_worker_store: ResultsStore | None = None

# Rollout workers yield the CPU to the training an audit runs beside them (bank.removal.Trainer): a run waits
# for its longest training job (the retrain oracle), while the rollouts planned meanwhile have slack.
ROLLOUT_NICE = 10


def _init_pool_worker(runtime: RuntimeSpec, store_path: str) -> None:
    global _worker, _worker_store
    os.nice(ROLLOUT_NICE)
    _worker = ResidentWorker(runtime)
    _worker_store = ResultsStore(store_path)


def _run_pool_batch(batch: Batch) -> list[EpisodeRecord]:
    assert _worker is not None and _worker_store is not None
    return _worker.run(batch, _worker_store.add_episode)


class ProcessExecutor(Executor):
    """A pool of spawned processes, each building its runtime once (spawn: no forked torch or simulator state)."""

    name = "process"
    worker_commits = True

    def __init__(self, runtime: RuntimeSpec, store_path: Path, workers: int):
        super().__init__(runtime, store_path)
        if workers < 1:
            raise TvauditError(f"--workers must be >= 1 (got {workers})")
        self.workers = workers
        self._pool = spawn_pool(workers, _init_pool_worker, (runtime, str(store_path)))

    def run(self, batches: Sequence[Batch], on_episode: OnEpisode) -> None:
        futures = {self._pool.submit(_run_pool_batch, b) for b in batches}
        try:
            while futures:
                done, futures = wait(futures, return_when=FIRST_COMPLETED)
                for f in done:
                    for rec in f.result():
                        on_episode(rec)
        except BaseException:
            for f in futures:
                f.cancel()
            raise

    def close(self) -> None:
        close_pool(self._pool)


# ray ------------------------------------------------------------------------
class _RayWorker:
    """A Ray actor around a ResidentWorker; returns records, the driver commits."""

    def __init__(self, runtime: RuntimeSpec):
        self.worker = ResidentWorker(runtime)

    def run(self, batch: Batch) -> list[EpisodeRecord]:
        return self.worker.run(batch)

    def isa_level(self) -> str:
        from tvaudit import isa

        return isa.level()


class RayExecutor(Executor):
    """Ray actors, one resident policy each; joins a running cluster if ray is already initialized or address is set."""

    name = "ray"

    def __init__(self, runtime: RuntimeSpec, store_path: Path, workers: int | None = None, address: str | None = None):
        super().__init__(runtime, store_path)
        try:
            import ray
        except ImportError as e:
            raise TvauditError("--executor ray needs ray: pip install 'tvaudit[ray]'") from e
        self._ray = ray
        if not ray.is_initialized():
            ray.init(address=address, log_to_driver=False)
        n = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        from tvaudit import isa

        # a cluster's workers do not share the driver's environment: the level's variables go with each actor
        actor = ray.remote(num_cpus=1, runtime_env={"env_vars": isa.environment()})(_RayWorker)
        self._actors = [actor.remote(runtime) for _ in range(n)]
        levels = set(ray.get([a.isa_level.remote() for a in self._actors]))
        if levels != {isa.level()}:
            self.close()
            raise TvauditError(f"ray workers compute at instruction level {', '.join(sorted(levels))}, the driver at "
                               f"{isa.level()}: their episodes would not be the driver's bits (tvaudit.isa)")

    def run(self, batches: Sequence[Batch], on_episode: OnEpisode) -> None:
        ray = self._ray
        queue = list(reversed(batches))
        running: dict = {}
        for a in self._actors:
            if queue:
                running[a.run.remote(queue.pop())] = a
        while running:
            done, _ = ray.wait(list(running), num_returns=1)
            ref = done[0]
            actor = running.pop(ref)
            records = ray.get(ref)
            if queue:
                running[actor.run.remote(queue.pop())] = actor
            for rec in records:
                on_episode(rec)

    def close(self) -> None:
        for a in self._actors:
            self._ray.kill(a)
        self._actors = []


EXECUTORS = ("local", "process", "ray")


def make_executor(kind: str, runtime: RuntimeSpec, store_path: Path, workers: int | None = None,
                  address: str | None = None, resident: Runtime | None = None) -> Executor:
    if kind == "local":
        return LocalExecutor(runtime, store_path, resident)
    if kind == "process":
        return ProcessExecutor(runtime, store_path, (os.cpu_count() or 1) if workers is None else workers)
    if kind == "ray":
        return RayExecutor(runtime, store_path, workers, address)
    raise TvauditError(f"unknown executor {kind!r}; choose one of {', '.join(EXECUTORS)}")
