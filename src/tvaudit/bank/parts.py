"""A build's parts (a bank's experts and multitask goal, a bank's expert variants) run inline or on spawned workers.

The parts are independent and seeded apart, so what they build is the same for any number of workers.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager

from tvaudit.rollout.pool import close_pool, spawn_pool


@contextmanager
def part_pool(workers: int) -> Iterator[ProcessPoolExecutor | None]:
    """`workers` spawned processes for a build's parts (rollout.pool), or None for one worker: the parts then run
    inline."""
    if workers == 1:
        yield None
        return
    pool = spawn_pool(workers)
    try:
        yield pool
    finally:
        close_pool(pool)  # after a failure: the queued parts are not run


def run_parts(fn: Callable[..., dict], jobs: list[tuple], pool: ProcessPoolExecutor | None, log: Callable[[str], None]):
    """fn(*job, log)'s results as they finish: inline without a pool, else fn(*job) on the pool, whose log lines come
    back under "log". The jobs are independent and seeded apart, so the result is the same for any number of
    workers."""
    if pool is None:
        for job in jobs:
            yield fn(*job, log)
        return
    futures = [pool.submit(fn, *job) for job in jobs]
    for f in as_completed(futures):
        result = f.result()
        for line in result.pop("log"):
            log(line)
        yield result

